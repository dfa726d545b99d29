"""Write this example's weights file from an ``ltbench train`` checkpoint.

    python export_weights.py CHECKPOINT_DIR TASK weights/relay.safetensors

The tensors are the checkpoint's ``model.safetensors``; the file's metadata
carries the checkpoint's ``config.json`` (``ltbench_spec``) and the task
(``ltbench_task``), which ``policy.py`` reads back.
"""

from __future__ import annotations

import sys
from pathlib import Path

from safetensors.torch import load_file, save_file


def export(checkpoint: Path, task: str, out: Path) -> None:
    tensors = load_file(str(checkpoint / "model.safetensors"))
    spec = (checkpoint / "config.json").read_text()
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out), metadata={"ltbench_spec": spec, "ltbench_task": task})


if __name__ == "__main__":
    export(Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]))

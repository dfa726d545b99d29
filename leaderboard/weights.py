"""Submissions of policies trained with ``ltbench train``: one safetensors file per task.

A checkpoint of ``ltbench train`` is a folder: ``config.json`` (its record:
the policy's registered name, model config, control rate and what it was
trained on) and ``model.safetensors`` (its tensors). The leaderboard takes
safetensors files only, so :func:`export` writes one file holding the
tensors, with the record (``ltbench_spec``) and the task (``ltbench_task``)
in its safetensors metadata: one file is the whole checkpoint.

:func:`make` is a ready submission factory for such files (a submission's
``policy.py`` can be ``from ltbench.leaderboard.weights import make``): it picks the
file trained on the task asked for and rebuilds the policy its record names
through the policy registry (``ltbench.policies``), exactly as ``ltbench
eval --checkpoint`` builds it. For a task it has no file for, or a control
rate other than the one trained at, it raises, and the board records that
task's episodes as failures naming the reason.

    python -m ltbench.leaderboard.weights CHECKPOINT_DIR TASK OUT.safetensors
"""

from __future__ import annotations

import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

from safetensors import safe_open
from safetensors.torch import load_file, save_file

from ltbench.core.errors import ConfigError
from ltbench.core.policy import Policy, make_policy
from ltbench.core.registry import task_id
from ltbench.learning.learned import PolicySpec
from ltbench.learning.learned import read_spec as read_checkpoint_spec

SPEC_KEY = "ltbench_spec"
TASK_KEY = "ltbench_task"


def export(checkpoint: str | Path, task: str, out: str | Path) -> Path:
    """Write ``checkpoint``'s tensors and record, trained on ``task``, as one file."""
    folder, out = Path(checkpoint), Path(out)
    spec = read_checkpoint_spec(folder)  # refuses a folder that is not a checkpoint
    tensors = load_file(str(folder / "model.safetensors"))
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out), metadata={SPEC_KEY: spec.to_json(),
                                           TASK_KEY: task_id(task)})
    return out


def read_record(path: str | Path) -> tuple[PolicySpec, str]:
    """The checkpoint record and the task id stored in a weights file's metadata."""
    path = Path(path)
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if SPEC_KEY not in meta or TASK_KEY not in meta:
        raise ConfigError(f"{path.name} has no {SPEC_KEY!r} and {TASK_KEY!r} metadata "
                          f"(write it with ltbench.leaderboard.weights.export)")
    return PolicySpec.from_json(meta[SPEC_KEY]), task_id(meta[TASK_KEY])


def load(path: str | Path, *, num_envs: int, seed: int | None) -> Policy:
    """The registered policy a weights file's record names, with its tensors.

    The registry's factories take checkpoint folders, so the file is laid
    out as one in a temporary folder (under ``TMPDIR``: the sandbox's
    scratch) for as long as the factory reads it."""
    spec, _ = read_record(path)
    with tempfile.TemporaryDirectory(prefix="ltbench-weights-") as tmp:
        (Path(tmp) / "config.json").write_text(spec.to_json())
        shutil.copyfile(path, Path(tmp) / "model.safetensors")
        return make_policy(spec.name, None, checkpoint=tmp, num_envs=num_envs, seed=seed)


def make(*, task: str, num_envs: int, seed: int | None, weights: list[Path],
         control_hz: float, **_: Any) -> Policy:
    """A submission factory: the policy for ``task`` from the weights file trained on it."""
    trained: dict[str, tuple[Path, PolicySpec]] = {}
    for path in weights:
        spec, on = read_record(path)
        trained[on] = (Path(path), spec)
    if task not in trained:
        raise ConfigError(f"no weights for {task}; this submission was trained on "
                          f"{', '.join(sorted(trained)) or 'nothing'} only")
    path, spec = trained[task]
    if spec.control_hz != control_hz:
        raise ConfigError(f"{path.name} was trained at {spec.control_hz:g} Hz, "
                          f"evaluated at {control_hz:g} Hz")
    return load(path, num_envs=num_envs, seed=seed)


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python -m ltbench.leaderboard.weights CHECKPOINT_DIR TASK OUT.safetensors")
    print(export(sys.argv[1], sys.argv[2], sys.argv[3]))

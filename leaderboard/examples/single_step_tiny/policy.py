"""An example submission: ltbench's single-step baseline, loaded from safetensors.

The weights file holds the model's tensors; its safetensors metadata holds
the checkpoint's record (``ltbench_spec``: the policy name, model config,
control rate and what it was trained on), so one file is the whole
checkpoint. ``export_weights.py`` beside this file writes it from a
checkpoint of ``ltbench train``.

The factory is called once per task. This model was trained on Relay only;
for another task it raises, and the leaderboard records that task's
episodes as failures that name the reason.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from safetensors import safe_open
from safetensors.torch import load_file

from ltbench.learned import LearnedPolicy, PolicySpec
from ltbench.model import PolicyModel
from ltbench.registry import task_id

SPEC_KEY = "ltbench_spec"
TASK_KEY = "ltbench_task"


def read_spec(path: Path) -> tuple[PolicySpec, str]:
    """The checkpoint record and the task stored in a weights file's metadata."""
    with safe_open(str(path), "pt") as f:
        meta = f.metadata() or {}
    if SPEC_KEY not in meta or TASK_KEY not in meta:
        raise ValueError(f"{path.name} has no {SPEC_KEY!r} and {TASK_KEY!r} metadata")
    return PolicySpec.from_json(meta[SPEC_KEY]), meta[TASK_KEY]


def make(*, task: str, num_envs: int, seed: int | None, weights: list[Path],
         control_hz: float, **_: Any) -> LearnedPolicy:
    """The single-step policy for ``task`` from the weights file trained on it."""
    trained = {}
    for path in weights:
        spec, on = read_spec(path)
        trained[task_id(on)] = (path, spec)
    if task not in trained:
        raise ValueError(f"no weights for {task}; this submission was trained on "
                         f"{', '.join(sorted(trained))} only")
    path, spec = trained[task]
    if spec.control_hz != control_hz:
        raise ValueError(f"{path.name} was trained at {spec.control_hz} Hz, "
                         f"evaluated at {control_hz} Hz")
    model = PolicyModel(spec.model)
    model.load_state_dict(load_file(str(path)))
    return LearnedPolicy(model, spec, num_envs, seed=seed)

"""Reference entries: ltbench's own policies that cannot be submissions, on the board.

A board of submissions says little without its bounds beside it. Three
references cannot enter as submissions, because a submission may observe
only ``state``, ``rgb`` or ``state+rgb``:

- ``expert``: the scripted expert, which reads the simulator (the hidden
  state and the stage); the upper bound. Its probe is the recorded expert's
  own chunks (accuracy 1.0 by construction);
- ``random``: uniform random actions; the floor;
- a weights file (:mod:`ltbench.leaderboard.weights`) of a learned policy that
  observes ``privileged``: the stage oracle ``oracle_stage``, told the stage
  a memory policy has to remember; the gap between it and ``single_step``
  is the task's memory gap.

They are ltbench's own code, so they run in the evaluator's process (no
sandbox) under the same :class:`ltbench.leaderboard.evaluate.EvalPlan` as a
submission: the same seeds, configurations, probe episodes and latency
positions (their latency has no pipe in it). Their entries say
``"reference": true`` and the page labels them as references.

    ltbench leaderboard reference expert|random|WEIGHTS.safetensors [--name N] [plan options]
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.core.policy import Policy, make_policy
from ltbench.leaderboard.evaluate import EvalPlan, PolicyStarter, evaluate
from ltbench.leaderboard.sandbox import SandboxLimits
from ltbench.leaderboard.submission import Submission, weight_elements

SCRIPTED = {
    "expert": "scripted expert (reads the simulator)",
    "random": "uniform random actions",
}
AUTHORS = ("ltbench maintainers",)
CONTACT = "https://github.com/ltbench/ltbench/issues"


@dataclass(frozen=True)
class InProcess:
    """A :data:`ltbench.leaderboard.evaluate.Starter` for a trusted policy built in this process."""

    build: Callable[[Any, int, int], Policy]
    """``build(env, num_envs, seed)``."""
    replays_expert: bool = False
    """The probe scores the recorded expert's chunks (the scripted expert acts
    from the simulator, so it cannot be teacher-forced on observations)."""

    def __call__(self, staged: Submission, task: str, seed: int, limits: SandboxLimits,
                 started: list[Any]) -> PolicyStarter:
        def start(env: Any, num_envs: int) -> Policy:
            policy = self.build(env, num_envs, seed)
            started.append(policy)
            return policy

        return start


def reference(which: str, *, name: str | None = None, control_hz: float = 5.0,
              compute: str = "") -> tuple[Submission, InProcess]:
    """The record and starter of a reference: ``expert``, ``random`` or a weights file."""
    if which in SCRIPTED:
        policy = which
        record = _record(name or f"{which} (reference)", f"reference:{which}", 1, control_hz,
                         "state", compute or SCRIPTED[which], which.encode(), 0)
        return record, InProcess(lambda env, n, seed: make_policy(policy, env, seed=seed),
                                 replays_expert=which == "expert")
    path = Path(which)
    if not path.is_file():
        raise ConfigError(f"reference {which!r}: not 'expert', 'random' or a weights file")
    from ltbench.leaderboard.weights import load, read_record

    spec, task = read_record(path)
    record = _record(name or f"{spec.name} (reference, {spec.preset}, "
                     f"{task.removeprefix('ltbench/')})",
                     f"reference:{spec.name}", spec.context_length, spec.control_hz,
                     spec.obs_mode, compute or spec.trained_on, path.read_bytes(),
                     weight_elements(path))
    return record, InProcess(lambda env, n, seed: load(path, num_envs=n, seed=seed))


def evaluate_reference(which: str, plan: EvalPlan, board: str | Path, *,
                       name: str | None = None, control_hz: float = 5.0,
                       log: Callable[[str], None] | None = None) -> Path:
    """Evaluate a reference under ``plan`` and write its entry under ``board``."""
    record, starter = reference(which, name=name, control_hz=control_hz)
    return evaluate(record, plan, board, log, starter=starter)


def _record(name: str, entry_point: str, context_length: int, control_hz: float,
            obs_mode: str, compute: str, content: bytes, parameters: int) -> Submission:
    return Submission(
        folder=Path("."), name=name, authors=AUTHORS, contact=CONTACT, license="Apache-2.0",
        entry_point=entry_point, weights=(), context_length=context_length, compute=compute,
        control_hz=float(control_hz), obs_mode=obs_mode, files=(),
        sha256=hashlib.sha256(entry_point.encode() + b"\0" + content).hexdigest(),
        weight_parameters=parameters)

"""Shared types: the observation and action aliases, and the records that
travel between environments, policies, the runner and the results CSV."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

Obs = dict[str, Any]
"""One environment's observation (the ``Dict`` space of DESIGN 3.1)."""
ObsBatch = dict[str, Any]
"""A batch of observations: every value has a leading batch axis
(``instruction`` is a tuple of strings)."""
Action = npt.NDArray[np.float32]
ActionBatch = npt.NDArray[np.float32]
BoolMask = npt.NDArray[np.bool_]

ACTION_DIM = 16
ARM_NAMES = ("left", "right")
CAMERAS = ("top", "bottom", "left_wrist", "right_wrist")
OBS_MODES = ("state", "rgb", "state+rgb", "privileged")
MODES = ("language", "one_shot")
TAKEOVER_OUTCOMES = ("completed", "wrong_branch", "broken_rule", "motor_failure")
"""How an expert-prefix takeover ended (:meth:`ltbench.envs.base.LtbenchEnv.takeover_outcome`),
checked in this order: the stage completed; the aliased decision taken the
other way (the task's :meth:`~ltbench.envs.base.LtbenchEnv.wrong_branch`); another
rule broken; else the right branch, not executed (a motor failure)."""
COMMITS = ("noise", "clean", "last")
"""How :meth:`PolicyModel.sample` commits the temporal state of a timestep.

``"noise"`` (the default): one more pass at tau = 0 over a fresh noise
chunk, drawn apart from the noise the chunk was sampled from (tau = 0 is
the flow time training sees most often), so the state carried forward
holds what the timestep observed and nothing of the chunk the policy
chose. ``"clean"``: one more pass over the final chunk at tau = 0.999.
``"last"``: the last denoising pass's own update.

Why the default is ``"noise"``: a temporal layer that remembers the chunks
it chose can learn to copy its own last actions (the copycat problem), and
closed-loop errors then persist instead of being corrected. Measured at
``tiny`` on Relay (context 64, 20 evaluation episodes): a Gated DeltaNet
trained 1,600 steps completed 1 committing the clean chunk and 9
committing noise; one trained 600 steps more completed 6 (clean), 11
(last), 15 (noise), and 8 when the noise committed was the chunk's own
starting noise (which the chosen chunk depends on) rather than a fresh
draw."""


@dataclass(frozen=True)
class TaskSpec:
    """What the registry knows of a task before it is built.

    ``entry_point`` is a lazy ``"module:Class"`` string, so listing tasks
    imports no simulator code.
    """

    id: str
    entry_point: str
    modes: tuple[str, ...]
    hooks: tuple[str, ...]
    n_configs: int
    split_sizes: dict[str, int]
    episode_seconds: float
    default_control_hz: int = 30
    description: str = ""

    def max_episode_steps(self, control_hz: float | None = None) -> int:
        """The time limit in control steps at ``control_hz``."""
        hz = self.default_control_hz if control_hz is None else control_hz
        return round(self.episode_seconds * hz)


@dataclass(frozen=True)
class PolicyMetadata:
    """What a policy says about itself (DESIGN 5)."""

    name: str
    parameter_count: int = 0
    trained_on: str = ""
    constant_memory: bool = True


@dataclass
class EpisodeResult:
    """One finished episode, as the runner reports it."""

    task: str
    config: int
    seed: int
    score: float
    success: bool
    stages: list[str]
    fired: list[dict[str, Any]]
    recovered: list[bool]
    steps: int
    sha256: str
    mode: str = "language"
    split: str = "test"
    policy: str = ""
    wall_s: float = 0.0
    latency_ms_mean: float = 0.0
    latency_ms_p95: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)
    control_hz: float | None = None
    obs_mode: str = ""

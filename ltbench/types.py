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

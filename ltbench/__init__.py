"""ltbench: a gymnasium benchmark suite for long-context robot policies.

``import ltbench`` registers every task with gymnasium, so
``gymnasium.make("ltbench/Relay-v0")`` works without importing ``envs``.
"""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from ltbench.core.registry import register_gymnasium

__version__ = "0.1.1"

register_gymnasium()


def make(task: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """``gymnasium.make`` of a task given with or without ``ltbench/``.

    The episode ends at the task's time limit in simulated seconds at every
    ``control_hz``: the env truncates itself (``env.unwrapped.max_episode_steps``),
    the same through plain ``gymnasium.make``."""
    from ltbench.core.registry import task_spec

    return gym.make(task_spec(task).id, **kwargs)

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

from ltbench.registry import register_gymnasium

__version__ = "0.1.0"

register_gymnasium()


def make(task: str, **kwargs: Any) -> gym.Env[Any, Any]:
    """``gymnasium.make`` with the time limit scaled to ``control_hz``.

    Gymnasium registers each task's time limit at its default control rate;
    this helper recomputes it when ``control_hz`` is given, so an episode
    lasts the same simulated time at every rate.
    """
    from ltbench.registry import task_spec

    spec = task_spec(task)
    hz = kwargs.get("control_hz")
    steps = spec.max_episode_steps(float(hz) if hz is not None else None)
    return gym.make(spec.id, max_episode_steps=steps, **kwargs)

"""What the Pup Go Car and Gear Bot tests share: making a task by its spec,
reading MuJoCo's warnings, and stepping the scripted expert to an event."""

from __future__ import annotations

from typing import Any, TypeVar

import gymnasium as gym
import mujoco

from ltbench.core.types import TaskSpec

T = TypeVar("T")


def make_task(spec: TaskSpec, **kwargs: Any) -> gym.Env[Any, Any]:
    """``gym.make`` of the task, registering it first where it is not yet."""
    if spec.id not in gym.registry:
        gym.register(spec.id, entry_point=spec.entry_point,
                     max_episode_steps=spec.max_episode_steps())
    return gym.make(spec.id, **kwargs)


def unwrapped_as(env: gym.Env[Any, Any], cls: type[T]) -> T:
    u = env.unwrapped
    assert isinstance(u, cls)
    return u


def mujoco_warnings(u: Any) -> dict[str, int]:
    """MuJoCo's warning counts that are not zero, by name."""
    return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(u.data.warning)
            if w.number}


def expert_until(u: Any, reached: int, limit: int = 1500) -> dict[str, Any]:
    """Step the expert until ``reached`` rubric events are reached (or the
    episode ends); the last info."""
    info: dict[str, Any] = u.result.info()
    for _ in range(limit):
        if u.task_state.reached >= reached:
            return info
        _, _, terminated, _, info = u.step(u.expert_action())
        if terminated:
            return info
    raise AssertionError(f"the expert did not reach {reached} events: {u.result}")

"""``make soak``: random actions on a task, checking that the physics stays
finite and MuJoCo raises no warning."""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from ltbench.evaluation.rollout import make_env


def soak(task: str, steps: int, seed: int = 0, obs_mode: str = "state") -> dict[str, Any]:
    """Random actions for ``steps`` steps (resetting as episodes end): is the
    state finite, and did MuJoCo warn?"""
    import mujoco

    env = make_env(task, obs_mode=obs_mode)
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    finite, episodes = True, 1
    data = env.unwrapped.data
    warnings: dict[str, int] = {}
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 16).astype(np.float32))
        finite &= bool(np.isfinite(obs["proprio"]).all() and np.isfinite(data.qpos).all())
        if terminated or truncated:
            _collect_warnings(data, warnings, mujoco)
            episodes += 1
            obs, _ = env.reset(seed=seed + episodes)
    _collect_warnings(data, warnings, mujoco)
    elapsed = time.perf_counter() - start
    env.close()
    return {"task": task, "steps": steps, "episodes": episodes, "finite": finite,
            "warnings": warnings, "steps_per_second": steps / elapsed}


def _collect_warnings(data: Any, into: dict[str, int], mujoco: Any) -> None:
    for i in range(int(mujoco.mjtWarning.mjNWARNING)):
        n = int(data.warning[i].number)
        if n:
            name = mujoco.mjtWarning(i).name
            into[name] = into.get(name, 0) + n

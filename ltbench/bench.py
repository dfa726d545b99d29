"""``ltbench bench``: performance figures, each a ratio measured in one run.

This first version measures the environment: per task and observation mode,
the wall time of ``env.step`` against the same physics stepped bare, i.e.
the same number of ``mujoco.mj_step`` substeps on the same model from the
same state with the same mocap targets and controls. The ratio is the
framework's overhead (target at most 1.3 with state observations). Each
figure is the median over repeats of the ratio measured back to back; the machine and versions are
printed beside it.
"""

from __future__ import annotations

import platform
import statistics
import time
from typing import Any

import mujoco
import numpy as np

from ltbench.runner import make_env


def env_overhead(task: str, obs_mode: str = "state", steps: int = 300, repeats: int = 5,
                 seed: int = 0) -> dict[str, Any]:
    """Env-step wall time over bare ``mj_step`` time for an expert episode's actions."""
    env = make_env(task, obs_mode=obs_mode)
    base = env.unwrapped
    base.reset(seed=seed)
    actions, mocap_pos, mocap_quat, ctrl = [], [], [], []
    for _ in range(steps):
        a = base.expert_action()
        actions.append(a)
        base.step(a)
        mocap_pos.append(base.data.mocap_pos.copy())
        mocap_quat.append(base.data.mocap_quat.copy())
        ctrl.append(base.data.ctrl.copy())
    env_times, bare_times, ratios = [], [], []
    for _ in range(repeats):
        base.reset(seed=seed)
        t0 = time.perf_counter()
        for a in actions:
            base.step(a)
        env_times.append(time.perf_counter() - t0)
        base.reset(seed=seed)
        m, d, n = base.model, base.data, base.n_substeps
        t0 = time.perf_counter()
        for k in range(steps):
            d.mocap_pos[:] = mocap_pos[k]
            d.mocap_quat[:] = mocap_quat[k]
            d.ctrl[:] = ctrl[k]
            mujoco.mj_step(m, d, nstep=n)
        bare_times.append(time.perf_counter() - t0)
        ratios.append(env_times[-1] / bare_times[-1])
    env.close()
    e, b = statistics.median(env_times), statistics.median(bare_times)
    return {
        "env_step_ms": 1e3 * e / steps,
        "bare_step_ms": 1e3 * b / steps,
        "overhead_ratio": statistics.median(ratios),
        "substeps": base.n_substeps,
        "steps": steps,
        "repeats": repeats,
    }


def machine() -> dict[str, str]:
    import torch

    return {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "processor": platform.processor() or "unknown",
        "cpus": str(len(__import__("os").sched_getaffinity(0))),
        "mujoco": mujoco.__version__,
        "numpy": np.__version__,
        "torch": torch.__version__,
    }


def bench_env(tasks: list[str], obs_modes: list[str], steps: int, repeats: int) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for task in tasks:
        out[task] = {m: env_overhead(task, m, steps=steps, repeats=repeats) for m in obs_modes}
    return out

"""``ltbench bench env``: the framework's overhead over bare physics, and rendering.

For each task and observation mode, the wall time of ``env.step`` (the
unwrapped env: gymnasium's wrappers are not ours to tune) against the same
physics stepped bare: the same number of ``mujoco.mj_step`` substeps on the
same model, from the same state, with the mocap targets and controls that
the env set at each step. The actions are the scripted expert's, recorded
once; each repeat replays them through ``env.step`` and then bare, back to
back, and the figure is the median of the repeats' ratios. Gymnasium's
``Ant-v5`` is measured the same way in the same run (seeded random actions,
``data.ctrl`` then ``frame_skip`` substeps), as a reference for what a
gymnasium MuJoCo env costs over its physics. A state-mode figure meets its
target (``met``) at or below both ``STATE_TARGET`` and Ant-v5's ratio of
the same run (``ant_v5_ratio``).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence
from typing import Any

import mujoco
import numpy as np

from ltbench.core.types import CAMERAS
from ltbench.evaluation.rollout import make_env

STATE_TARGET = 1.3
"""Overhead ratio target with state observations (DESIGN 9)."""
STATE_MODES = ("state", "privileged")
"""The observation modes the target applies to (no images)."""


def _paired(run_env: Callable[[], None], run_bare: Callable[[], None],
            reset: Callable[[], None], steps: int, repeats: int) -> dict[str, Any]:
    """Time ``run_env`` and ``run_bare`` (each ``steps`` control steps from
    ``reset``) back to back ``repeats`` times; the median of the ratios."""
    env_s, bare_s, ratios = [], [], []
    for _ in range(repeats):
        reset()
        t0 = time.perf_counter()
        run_env()
        env_s.append(time.perf_counter() - t0)
        reset()
        t0 = time.perf_counter()
        run_bare()
        bare_s.append(time.perf_counter() - t0)
        ratios.append(env_s[-1] / bare_s[-1])
    return {
        "env_step_ms": 1e3 * statistics.median(env_s) / steps,
        "bare_step_ms": 1e3 * statistics.median(bare_s) / steps,
        "overhead_ratio": statistics.median(ratios),
        "steps": steps,
        "repeats": repeats,
    }


def env_overhead(task: str, obs_mode: str = "state", steps: int = 400, repeats: int = 7,
                 seed: int = 0) -> dict[str, Any]:
    """Env-step wall time over bare ``mj_step`` time for an expert episode's actions."""
    env = make_env(task, obs_mode=obs_mode)
    base = env.unwrapped
    m, d, n = base.model, base.data, base.n_substeps
    base.reset(seed=seed)
    actions, mocap_pos, mocap_quat, ctrl = [], [], [], []
    for _ in range(steps):
        a = base.expert_action()
        actions.append(a)
        base.step(a)
        mocap_pos.append(d.mocap_pos.copy())
        mocap_quat.append(d.mocap_quat.copy())
        ctrl.append(d.ctrl.copy())

    def run_env() -> None:
        for a in actions:
            base.step(a)

    def run_bare() -> None:
        for k in range(steps):
            d.mocap_pos[:] = mocap_pos[k]
            d.mocap_quat[:] = mocap_quat[k]
            d.ctrl[:] = ctrl[k]
            mujoco.mj_step(m, d, nstep=n)

    try:
        out = _paired(run_env, run_bare, lambda: base.reset(seed=seed), steps, repeats)
    finally:
        env.close()
    target = STATE_TARGET if obs_mode in STATE_MODES else None
    return {**out, "substeps": n, "target": target,
            "met": None if target is None else out["overhead_ratio"] <= target}


def gymnasium_overhead(env_id: str = "Ant-v5", steps: int = 400, repeats: int = 7,
                       seed: int = 0) -> dict[str, Any]:
    """:func:`env_overhead` for a gymnasium MuJoCo env (seeded random actions)."""
    import gymnasium as gym

    env = gym.make(env_id)
    base: Any = env.unwrapped
    m, d, n = base.model, base.data, base.frame_skip
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(steps)]

    def run_env() -> None:
        for a in actions:
            base.step(a)

    def run_bare() -> None:
        for a in actions:
            d.ctrl[:] = a
            mujoco.mj_step(m, d, nstep=n)

    try:
        out = _paired(run_env, run_bare, lambda: base.reset(seed=seed), steps, repeats)
    finally:
        env.close()
    return {**out, "substeps": n, "gymnasium": gym.__version__}


def render_cost(task: str, frames: int = 20, sizes: Sequence[tuple[int, int]] = (
        (64, 64), (240, 320)), seed: int = 0) -> dict[str, Any]:
    """Milliseconds per camera frame (median), per camera and frame size
    (64 x 64: an ``rgb`` observation's; 240 x 320: ``render()``'s)."""
    env = make_env(task, obs_mode="state")
    base = env.unwrapped
    base.reset(seed=seed)
    out: dict[str, Any] = {}
    try:
        for h, w in sizes:
            per_cam = {}
            for cam in CAMERAS:
                base.render_camera(cam, h, w)  # the renderer's first frame sets it up
                times = []
                for _ in range(frames):
                    t0 = time.perf_counter()
                    base.render_camera(cam, h, w)
                    times.append(time.perf_counter() - t0)
                per_cam[cam] = 1e3 * statistics.median(times)
            out[f"{h}x{w}"] = {"ms_per_frame": per_cam,
                               "mean_ms_per_frame": float(np.mean(list(per_cam.values())))}
    finally:
        env.close()
    return {**out, "frames": frames}


def bench_env(tasks: Sequence[str], obs_modes: Sequence[str], steps: int, repeats: int,
              image_steps: int, render_frames: int,
              log: Callable[[str], None] = lambda _: None) -> dict[str, Any]:
    """The ``env`` section: per task (short name) and obs mode, the Ant-v5
    reference beside them, and the rendering cost per task."""
    per_task: dict[str, Any] = {}
    render: dict[str, Any] = {}
    for task in tasks:
        name = task.removeprefix("ltbench/")
        per_task[name] = {}
        for mode in obs_modes:
            log(f"env: {name} {mode}")
            n = image_steps if "rgb" in mode else steps
            per_task[name][mode] = env_overhead(task, mode, steps=n, repeats=repeats)
        render[name] = render_cost(task, frames=render_frames)
    log("env: gymnasium Ant-v5")
    ant = gymnasium_overhead("Ant-v5", steps, repeats)
    for per_mode in per_task.values():  # the target: at most 1.3 and at most Ant-v5's
        for r in per_mode.values():
            if r["target"] is not None:
                r["ant_v5_ratio"] = ant["overhead_ratio"]
                r["met"] = r["overhead_ratio"] <= min(r["target"], ant["overhead_ratio"])
    return {"env": per_task, "env_reference": {"Ant-v5": ant}, "render": render}

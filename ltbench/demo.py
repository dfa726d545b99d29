"""``make demo`` and ``make soak``: the main job, and the random soak.

The demo is a part of the tiny context-scaling experiment (``ltbench
reproduce scaling --preset tiny``) on Relay: Gated DeltaNet trained at
context lengths 4, 16 and 64 beside single-step, with the expert and the
random policy as references, each scored closed loop and by the memory
probe. It writes the results CSV (one row per episode), the report with its
intervals, and the plots (closed-loop score and probe accuracy against
context length), and prints where they are. It trains fewer steps than the
preset (``DEMO_STEPS``) to finish in minutes on a laptop CPU, so its
closed-loop scores are a smoke test; the probe already separates memory
from none at these steps.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.runner import make_env

DEMO_TASK = "ltbench/Relay-v0"
DEMO_POLICIES = ("gdn", "single_step", "expert", "random")
DEMO_CONTEXTS = (4, 16, 64)
DEMO_STEPS = 800
DEMO_EPISODES = 10


def run_demo(out: Path, *, steps: int = DEMO_STEPS, episodes: int = DEMO_EPISODES,
             contexts: tuple[int, ...] = DEMO_CONTEXTS, workers: int = 2,
             cache: str | None = None, progress: bool = True,
             demos: int | None = None, probe_episodes: int | None = None) -> dict[str, Path]:
    """Run the demo sweep into ``out``; returns its files (results, report, plots).
    ``demos`` and ``probe_episodes`` shrink the preset's demonstrations and the
    probe's episodes (a smoke test of the command; ``None`` keeps them)."""
    from ltbench.reproduce import Overrides, reproduce

    overrides = Overrides(steps=steps, episodes=episodes, context_lengths=contexts,
                          policies=DEMO_POLICIES, demo_episodes=demos,
                          probe_episodes=probe_episodes)
    result = reproduce("scaling", "tiny", out, overrides=overrides, workers=workers,
                       cache=cache, progress=progress)
    if result.failed:
        raise RuntimeError("demo cells failed: " + "; ".join(result.failed))
    files = {"results": result.results, "report": result.files["report"],
             "plot": result.files["context_scaling_png"]}
    if "probe_scaling_png" in result.files:
        files["probe plot"] = result.files["probe_scaling_png"]
    return files


def draw_key_moments(task: str, seed: int, path: Path, only: set[str] | None = None,
                     columns: int | None = None) -> None:
    """Render the expert's episode at its start and at each stage change
    (or only where the new stage is in ``only``), ``columns`` frames a row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = make_env(task, render=True)
    base = env.unwrapped
    _, info = env.reset(seed=seed)
    frames = [(f"start ({info['stage_name']})", env.render())]
    stage = info["stage"]
    while True:
        _, _, terminated, truncated, info = env.step(base.expert_action())
        if info["stage"] != stage:
            stage = info["stage"]
            t = info["step"] / base.control_hz
            if only is None or info["stage_name"] in only:
                frames.append((f"t = {t:.1f} s: next {info['stage_name']}", env.render()))
        if terminated or truncated:
            break
    env.close()
    cols = columns or len(frames)
    rows = -(-len(frames) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.2 * cols, 2.8 * rows), squeeze=False)
    for ax in axes.flat:
        ax.axis("off")
    for ax, (title, frame) in zip(axes.flat, frames, strict=False):
        ax.imshow(frame)
        ax.set_title(title, fontsize=9)
    fig.suptitle(f"{task}: the scripted expert, seed {seed} (top camera)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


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

"""``make demo`` and ``make soak``: the main job for now, and the random soak.

The demo runs the scripted expert and the random policy on Relay for a few
seeds and the expert once on every other registered task, writes one
results-CSV row per episode, and draws Relay's expert episode at its key
moments (a PNG a person can look at).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.results import append_rows
from ltbench.runner import episode_row, make_env, run_episodes

DEMO_TASK = "ltbench/Relay-v0"


def run_demo(out: Path, seeds: int = 3) -> dict[str, Path]:
    """Write ``results.csv`` and ``relay_expert.png`` under ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "results.csv"
    csv_path.unlink(missing_ok=True)
    lines = []
    from ltbench.registry import task_specs

    runs = [(DEMO_TASK, policy, seeds) for policy in ("expert", "random")]
    runs += [(task, "expert", 1) for task in sorted(task_specs()) if task != DEMO_TASK]
    for task, policy, n in runs:
        results = list(run_episodes(task, policy, seed=0, episodes=n))
        append_rows(csv_path, [episode_row(r) for r in results])
        ok = sum(r.success for r in results)
        mean = float(np.mean([r.score for r in results]))
        lines.append(f"{task:<22} {policy:<7} {ok}/{len(results)} succeeded, "
                     f"mean score {mean:.3f}")
    print("\n".join(lines))
    png = out / "relay_expert.png"
    draw_key_moments(DEMO_TASK, seed=0, path=png)
    return {"results": csv_path, "picture": png}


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

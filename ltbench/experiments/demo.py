"""``make demo``: the main job.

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

from pathlib import Path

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
    from ltbench.experiments.reproduce import Overrides, reproduce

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

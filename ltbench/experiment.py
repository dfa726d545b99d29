"""``ltbench train`` and ``ltbench eval``: one learned policy, end to end.

Training without ``--data`` collects the preset's expert demonstrations
first and caches them (under ``$LTBENCH_CACHE``, default
``~/.cache/ltbench``), keyed by everything that decides their content, so a
second run reuses them. Evaluation runs on evaluation seeds, which never
overlap collection seeds.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ltbench.errors import ConfigError
from ltbench.learned import LearnedPolicy, PolicySpec
from ltbench.presets import Preset, preset
from ltbench.train import TrainConfig, train

DATA_OBS_MODE = "privileged"
"""Demonstrations are stored with the privileged keys, a superset of what
every state-based policy reads (the oracle reads ``stage``)."""


@dataclass(frozen=True)
class TrainPlan:
    """What the presets fix for a training run."""

    episodes: int
    steps: int
    batch_size: int
    lr: float
    noise: float


PLANS = {
    "tiny": TrainPlan(episodes=60, steps=600, batch_size=16, lr=1e-3, noise=0.1),
    "small": TrainPlan(episodes=150, steps=3000, batch_size=32, lr=5e-4, noise=0.1),
    "paper": TrainPlan(episodes=1000, steps=20_000, batch_size=16, lr=5e-5, noise=0.1),
}


def cache_root() -> Path:
    return Path(os.environ.get("LTBENCH_CACHE", Path.home() / ".cache" / "ltbench"))


def demonstrations(task: str, p: Preset, seed: int, obs_mode: str, workers: int = 1,
                   root: Path | None = None, progress: bool = False) -> Path:
    """The preset's expert demonstrations for ``task``, collected once and cached."""
    from ltbench.data import CollectConfig, collect

    plan = PLANS[p.name]
    mode = DATA_OBS_MODE if obs_mode in ("state", "privileged") else obs_mode
    out = (root or cache_root() / "datasets") / f"{p.name}-seed{seed}"
    report = collect(CollectConfig(task=task, episodes=plan.episodes, out=str(out), seed=seed,
                                   noise=plan.noise, workers=workers, obs_mode=mode,
                                   control_hz=p.control_hz), progress=progress)
    return Path(report.path)


def model_overrides(p: Preset, name: str) -> dict[str, Any]:
    """The preset's model size for a policy (registers only for sequence models)."""
    sequence = name not in ("single_step", "history", "oracle_stage")
    return {"d_model": p.d_model, "n_blocks": p.blocks, "chunk": p.chunk,
            "registers": p.registers if sequence else 0}


def train_policy(policy: str, task: str, *, context_length: int, preset_name: str = "tiny",
                 obs_mode: str = "state", data: str | None = None, init: str | None = None,
                 seed: int = 0, out: str, steps: int | None = None, workers: int = 1,
                 progress: bool = True) -> tuple[Path, list[float]]:
    """Train one policy on one task's demonstrations; returns the checkpoint and losses."""
    import ltbench
    from ltbench.loader import SequenceLoader, read_episodes
    from ltbench.policy import make_policy
    from ltbench.registry import task_id

    p = preset(preset_name)
    task = task_id(task)
    plan = PLANS[p.name]
    path = Path(data) if data else demonstrations(task, p, seed, obs_mode, workers,
                                                  progress=progress)
    env = ltbench.make(task, obs_mode=obs_mode, control_hz=p.control_hz)
    try:
        learned = make_policy(policy, env, seed=seed, checkpoint=init,
                              model=model_overrides(p, policy))
    finally:
        env.close()
    if not isinstance(learned, LearnedPolicy):
        raise ConfigError(f"policy {policy!r} is not a learned policy; nothing to train")
    spec = PolicySpec(name=learned.spec.name, model=learned.spec.model,
                      context_length=max(context_length, learned.context_length),
                      obs_mode=obs_mode, control_hz=p.control_hz,
                      trained_on=f"{task} expert demonstrations ({path.name}), preset {p.name}")
    seq_len = context_length if learned.model.has_temporal else max(
        1, learned.spec.model.history_gap + 1)
    loader = SequenceLoader(read_episodes(path), context_length=seq_len,
                            chunk_size=spec.model.chunk, batch_size=plan.batch_size, seed=seed)
    cfg = TrainConfig(steps=steps or plan.steps, lr=plan.lr, seed=seed,
                      warmup=min(50, (steps or plan.steps) // 10))
    losses = train(learned.model, _forever(loader), cfg, spec, out=out, progress=progress)
    return Path(out), losses


def _forever(loader: Any) -> Iterator[Any]:
    while True:
        yield loader.sample()

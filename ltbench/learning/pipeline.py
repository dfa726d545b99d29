"""``ltbench train`` and ``ltbench eval``: one learned policy, end to end.

Training without ``--data`` collects the preset's expert demonstrations
first and caches them (under ``$LTBENCH_CACHE``, default
``~/.cache/ltbench``), keyed by everything that decides their content, so a
second run reuses them. Evaluation runs on evaluation seeds, which never
overlap collection seeds.

Under ``torchrun`` (``torchrun --nproc_per_node 2 -m ltbench.cli.main train ...``)
training is data parallel (:mod:`ltbench.learning.train`): rank 0 collects the
demonstrations while the others wait and then read its cache, each rank
samples its own batches (loader seed ``seed + rank``), and only rank 0
writes the checkpoint and the held-out error.
"""

from __future__ import annotations

import functools
import json
import os
import warnings
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ltbench.core.errors import ConfigError
from ltbench.core.presets import Preset, preset
from ltbench.learning.learned import LearnedPolicy, PolicySpec
from ltbench.learning.train import TrainConfig, train

if TYPE_CHECKING:
    from ltbench.data.collect import CollectConfig

DATA_VERSION = "v2"
"""Bumped when what a collection records changes (v2: noise-free labels)."""


@functools.cache
def data_version() -> str:
    """:data:`DATA_VERSION` and a hash of the ``ltbench.envs`` package's source
    (the tasks and their experts): the name of every cached collection carries
    it, so demonstrations recorded before an env or expert change are never
    trained on after it."""
    from ltbench.core.source import source_hash

    return f"{DATA_VERSION}-envs{source_hash(('ltbench.envs',))[:10]}"


DATA_OBS_MODE = "privileged"
"""Demonstrations are stored with the privileged keys, a superset of what
every state-based policy reads (the oracle reads ``stage``)."""


@dataclass(frozen=True)
class TrainPlan:
    """What the presets fix for a training run.

    ``timesteps`` is the number of timesteps per batch, whatever the
    context length: a batch holds ``timesteps // context`` sequences, so a
    single-step model sees as many samples per step as a sequence model
    (a matched compute budget, DESIGN 6).
    """

    episodes: int
    steps: int
    timesteps: int
    lr: float
    """Peak learning rate. At ``tiny`` the held-out error of a single-step
    model after 800 steps was 0.70 of the mean action's at 1e-3 and 0.29
    at 3e-3; at 1,600 steps 0.20, and the oracle completed 20 of 20 Relay
    episodes (15 of 20 after 800). The tiny plan's 2,400 steps are for the
    sequence models: a Gated DeltaNet at context 64 completed 9 of 20 Relay
    episodes after 1,600 steps (held-out error 0.19) and 16 of 20 after
    2,400 (0.16), committing fresh noise (:data:`ltbench.core.types.COMMITS`);
    committing the clean chunk, 1 of 10 and 13 of 20. Every policy gets
    the same steps; RoboTTT started from its single-step base needs more
    (``--steps 3600``: 17, 18 and 18 of 20 over training seeds 0 to 2,
    against 20, 7 and 19 after 2,400)."""
    noise: float
    """Expert action noise. Per-second drift grows as ``noise / sqrt(control_hz)``,
    so 0.03 at 5 Hz drifts like 0.07 at 30 Hz. With 0.1 at 5 Hz the Relay
    expert, which switches between approach, descent and rise at
    millimetre thresholds, chattered and timed out in all 60 tiny
    demonstrations, and even a plain regressor's held-out error was 0.8 of
    the mean action's (0.24 at 0.03, 0.07 without noise)."""
    heldout: int
    """Collected episodes kept out of training to measure the held-out error."""


PLANS = {
    "tiny": TrainPlan(episodes=60, steps=2400, timesteps=256, lr=3e-3, noise=0.03, heldout=6),
    # small: the tiny plan's demonstrations and learning rate at the tiny
    # model; 1,024 timesteps a step (the longest context, so a context-1024
    # batch is one whole sequence and every context length sees the same
    # real timesteps a step) for 1,500 steps
    "small": TrainPlan(episodes=60, steps=1500, timesteps=1024, lr=3e-3, noise=0.03,
                       heldout=6),
    "paper": TrainPlan(episodes=1000, steps=20_000, timesteps=16_384, lr=5e-5, noise=0.1,
                       heldout=20),
}


def cache_root() -> Path:
    return Path(os.environ.get("LTBENCH_CACHE", Path.home() / ".cache" / "ltbench"))


def demonstrations_config(task: str, p: Preset, seed: int, obs_mode: str, workers: int = 1,
                          root: Path | None = None) -> CollectConfig:
    """What :func:`demonstrations` collects, and where it caches it."""
    from ltbench.data.collect import CollectConfig

    plan = PLANS[p.name]
    mode = DATA_OBS_MODE if obs_mode in ("state", "privileged") else obs_mode
    name = f"{p.name}-seed{seed}-noise{plan.noise}-{data_version()}"
    out = (root or cache_root() / "datasets") / name
    return CollectConfig(task=task, episodes=plan.episodes, out=str(out), seed=seed,
                         noise=plan.noise, workers=workers, obs_mode=mode,
                         control_hz=p.control_hz)


def demonstrations(task: str, p: Preset, seed: int, obs_mode: str, workers: int = 1,
                   root: Path | None = None, progress: bool = False) -> Path:
    """The preset's expert demonstrations for ``task``, collected once and cached."""
    from ltbench.data.collect import collect

    config = demonstrations_config(task, p, seed, obs_mode, workers, root)
    return Path(collect(config, progress=progress).path)


def model_overrides(p: Preset, name: str) -> dict[str, Any]:
    """The preset's model size for a policy (registers only for sequence models)."""
    sequence = name not in ("single_step", "history", "oracle_stage")
    return {"d_model": p.d_model, "n_blocks": p.blocks, "chunk": p.chunk,
            "registers": p.registers if sequence else 0}


def train_policy(policy: str, task: str, *, context_length: int, preset_name: str = "tiny",
                 obs_mode: str = "state", data: str | Sequence[str] | None = None,
                 init: str | None = None,
                 seed: int = 0, out: str, steps: int | None = None, workers: int = 1,
                 progress: bool = True, model: dict[str, Any] | None = None,
                 policy_options: dict[str, Any] | None = None,
                 train_options: dict[str, Any] | None = None,
                 loader_options: dict[str, Any] | None = None) -> tuple[Path, list[float]]:
    """Train one policy on one task's demonstrations; returns the checkpoint and losses.

    ``data`` is one dataset or several (demonstration videos beside robot
    episodes, DAgger rollouts beside demonstrations); without it, the
    preset's cached expert demonstrations.
    ``model`` overrides the preset's model config (:func:`model_overrides`),
    ``policy_options`` go to the policy factory, ``train_options`` to
    :class:`TrainConfig` and ``loader_options`` (``mode``, ``pair_video``) to
    the :class:`~ltbench.learning.loader.SequenceLoader`: the ablations and DAgger
    arms of ``ltbench reproduce``."""
    import ltbench
    from ltbench.core.policy import make_policy
    from ltbench.core.registry import task_id
    from ltbench.learning import distributed
    from ltbench.learning.loader import SequenceLoader, read_episodes

    p = preset(preset_name)
    task = task_id(task)
    plan = PLANS[p.name]
    distributed.init_from_env()
    with distributed.main_first():
        paths = [Path(d) for d in ([data] if isinstance(data, str) else data or [])] or [
            demonstrations(task, p, seed, obs_mode, workers,
                           progress=progress and distributed.is_main())]
    hz = data_control_hz(paths, p, obs_mode) if data else p.control_hz
    env = ltbench.make(task, obs_mode=obs_mode, control_hz=hz)
    try:
        learned = make_policy(policy, env, seed=seed,
                              model={**model_overrides(p, policy), **(model or {})},
                              **_init_kwargs(init, policy), **(policy_options or {}))
    finally:
        env.close()
    if not isinstance(learned, LearnedPolicy):
        raise ConfigError(f"policy {policy!r} is not a learned policy; nothing to train")
    spec = PolicySpec(name=learned.spec.name, model=learned.spec.model,
                      context_length=(context_length if learned.model.has_temporal
                                      else max(context_length, learned.context_length)),
                      obs_mode=obs_mode, control_hz=hz,
                      trained_on=f"{task}: {', '.join(x.name for x in paths)}, preset {p.name}",
                      preset=p.name, train_steps=steps or plan.steps)
    seq_len = context_length if learned.model.has_temporal else max(
        1, learned.spec.model.history_gap + 1)
    episodes = [e for x in paths for e in read_episodes(x)]
    videos = [e for e in episodes if e.is_video]
    train_eps, heldout = split_heldout([e for e in episodes if not e.is_video], plan.heldout)
    train_eps += videos  # a video has no targets to hold out
    if init is None:
        fit_normalization(learned.model, train_eps)
    loader = SequenceLoader(train_eps, context_length=seq_len, chunk_size=spec.model.chunk,
                            batch_size=max(1, plan.timesteps // seq_len),
                            seed=seed + distributed.rank(), **(loader_options or {}))
    cfg = TrainConfig(steps=steps or plan.steps, lr=plan.lr, seed=seed,
                      warmup=min(50, (steps or plan.steps) // 10), **(train_options or {}))
    losses = train(learned.model, _forever(loader), cfg, spec, out=out, progress=progress)
    if heldout and distributed.is_main():
        probe = LearnedPolicy(learned.model, spec, num_envs=len(heldout), seed=seed)
        errors = heldout_chunk_error(probe, heldout, mean_action(train_eps))
        (Path(out) / "heldout.json").write_text(json.dumps(errors, indent=1))
    distributed.barrier()
    return Path(out), losses


OBS_PROVIDES = {"state": ("state", "privileged", "state+rgb"), "privileged": ("privileged",),
                "rgb": ("rgb", "state+rgb"), "state+rgb": ("state+rgb",)}
"""The dataset observation modes a policy's ``obs_mode`` can train on."""


def data_control_hz(paths: Sequence[Path], p: Preset, obs_mode: str) -> float:
    """The control rate a run on the datasets ``paths`` trains at: theirs.

    Datasets of two control rates, or whose observation mode lacks what
    ``obs_mode`` reads, are refused (:class:`ConfigError`); a rate other
    than the preset's is adopted with a warning, so the checkpoint
    records the rate it was trained at and ``eval`` runs it there."""
    from ltbench.data.datasets import read_metadata

    rates: dict[float, list[str]] = {}
    for path in paths:
        meta = read_metadata(path)
        kwargs = meta.get("env_kwargs", {})
        have = kwargs.get("obs_mode", "state")
        # a demonstration video holds no robot observations to read
        if meta.get("kind") != "video" and have not in OBS_PROVIDES.get(obs_mode, (obs_mode,)):
            raise ConfigError(f"dataset {path} was recorded with obs_mode {have!r}; a policy "
                              f"reading {obs_mode!r} cannot train on it (collect it with "
                              f"--obs-mode {obs_mode})")
        hz = kwargs.get("control_hz")
        rates.setdefault(float(hz if hz is not None else p.control_hz), []).append(str(path))
    if len(rates) > 1:
        found = "; ".join(f"{hz:g} Hz: {', '.join(ps)}" for hz, ps in sorted(rates.items()))
        raise ConfigError(f"the datasets were collected at different control rates ({found})")
    (hz,) = rates
    if hz != p.control_hz:
        warnings.warn(f"the data was collected at {hz:g} Hz; training at {hz:g} Hz, not the "
                      f"{p.name} preset's {p.control_hz} Hz", stacklevel=2)
    return hz


def _init_kwargs(init: str | None, policy: str) -> dict[str, Any]:
    """``--init`` of the same policy resumes from its weights; of another (RoboTTT
    from a single-step checkpoint), the policy's ``init`` option takes it."""
    from ltbench.learning.learned import read_spec

    if init is None:
        return {}
    return {"checkpoint": init} if read_spec(init).name == policy else {"init": init}


def split_heldout(episodes: list[Any], n: int) -> tuple[list[Any], list[Any]]:
    """The last ``n`` episodes (by seed) are held out; never fewer than one left to train."""
    ordered = sorted(episodes, key=lambda e: e.seed)
    n = min(n, len(ordered) - 1)
    return (ordered[:len(ordered) - n], ordered[len(ordered) - n:]) if n > 0 else (ordered, [])


def fit_normalization(model: Any, episodes: list[Any]) -> None:
    """The model's state and action statistics from the training episodes' steps."""
    import numpy as np
    import torch

    def cat(key: str) -> Any:
        return torch.as_tensor(np.concatenate([np.asarray(e.obs[key])[:len(e)]
                                               for e in episodes]))

    actions = np.concatenate([e.actions[e.phase == 0] for e in episodes])
    objects = cat("objects") if "objects" in episodes[0].obs else None
    model.fit_normalization(cat("proprio"), objects, torch.as_tensor(actions))


def mean_action(episodes: list[Any]) -> Any:
    import numpy as np

    return np.concatenate([e.actions[e.phase == 0] for e in episodes]).mean(0)


def heldout_chunk_error(policy: LearnedPolicy, episodes: list[Any], mean: Any) -> dict[str, float]:
    """Mean squared error of the sampled action chunks on held-out episodes
    (teacher-forced), against predicting the training data's mean action.

    Both over every real target entry of every step's chunk; ``ratio`` below
    0.5 is the bar that learning is real (a falling loss is not enough).
    """
    import numpy as np

    from ltbench.core.policy import teacher_forced_chunks

    h = policy.spec.model.chunk
    chunks = teacher_forced_chunks(policy, [e.obs for e in episodes],
                                   [[e.instruction] * len(e) for e in episodes])
    model_se, mean_se, count = 0.0, 0.0, 0
    for e, pred in zip(episodes, chunks, strict=True):
        n = len(e)
        ix = np.arange(n)[:, None] + np.arange(h)[None]  # (n, H)
        inside = (ix < n) & (e.phase[np.minimum(ix, n - 1)] == 0) & (e.phase[:, None] == 0)
        target = e.actions[np.minimum(ix, n - 1)]
        model_se += float((((np.clip(pred, -1, 1) - target) ** 2).mean(-1) * inside).sum())
        mean_se += float((((mean - target) ** 2).mean(-1) * inside).sum())
        count += int(inside.sum())
    model_mse, mean_mse = model_se / max(count, 1), mean_se / max(count, 1)
    return {"model_mse": model_mse, "mean_action_mse": mean_mse,
            "ratio": model_mse / mean_mse if mean_mse else float("nan"),
            "episodes": len(episodes), "chunks": count}


def _forever(loader: Any) -> Iterator[Any]:
    while True:
        yield loader.sample()

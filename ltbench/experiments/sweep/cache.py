"""The sweep's cache under ``$LTBENCH_CACHE`` (default ``~/.cache/ltbench``):
``checkpoints/``, one folder per training, which counts once its
:data:`MARKER` is written; ``datasets/``, the demonstrations and pools they
train on; ``plans/``, the expert-prefix takeover plans. Each is made once:
training and each collection hold an ``flock`` on their key, so two sweeps
(or two workers) never make the same one at once, and cells that need
different datasets of one task never wait for each other."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ltbench.experiments.sweep.spec import Cell, DataSpec, Training
from ltbench.experiments.sweep.versions import plan_code_version

if TYPE_CHECKING:
    from ltbench.data.collect import CollectConfig

MARKER = "sweep_training.json"


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``path`` (released if the holder dies)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def ensure_trained(training: Training, root: Path) -> tuple[Path, bool]:
    """The checkpoint of ``training``: from the cache, else trained into it.
    Returns the folder and whether it was trained now."""
    from ltbench.learning.pipeline import train_policy

    folder = root / training.dirname
    if (folder / MARKER).exists():
        return folder, False
    with _locked(root / f".{training.dirname}.lock"):
        if (folder / MARKER).exists():  # trained by another process meanwhile
            return folder, False
        init = None if training.init is None else ensure_trained(training.init, root)[0]
        data = ensure_data(training, root.parent / "datasets")
        shutil.rmtree(folder, ignore_errors=True)
        opts: dict[str, Any] = {k: dict(v) for k, v in training.options}
        t0 = time.perf_counter()
        _, losses = train_policy(
            training.policy, training.task, context_length=training.context_length,
            preset_name=training.preset, obs_mode=training.obs_mode, data=str(data),
            init=None if init is None else str(init), seed=training.train_seed,
            out=str(folder), steps=training.steps, progress=False, **opts)
        doc = {"key": training.key(), "identity": training.identity(), "steps": len(losses),
               "loss_first": losses[0] if losses else None,
               "loss_last": losses[-1] if losses else None,
               "wall_s": round(time.perf_counter() - t0, 3)}
        tmp = folder / f".{MARKER}.tmp"
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
        os.replace(tmp, folder / MARKER)
    return folder, True


def ensure_data(training: Training, root: Path) -> Path:
    """The training data of ``training``, collected once and cached (each
    dataset under its own lock)."""
    from ltbench.data.collect import collect

    spec = training.data
    if spec.kind == "path":
        assert spec.path is not None
        return Path(spec.path)
    driver = None
    if training.driver is not None:  # the DAgger pool's driving checkpoint
        driver = ensure_trained(training.driver, root.parent / "checkpoints")[0]
    config = expert_collection(training, root)
    if _preset_demonstrations(spec):
        short, seed = training.task.removeprefix("ltbench/"), training.train_seed
        with _locked(root / f".{short}-{training.preset}-seed{seed}-demonstrations.lock"):
            expert = Path(collect(config).path)
    else:
        expert = _collect(config)
    if spec.kind in ("expert", "one_shot"):
        return expert
    n = config.episodes
    if spec.kind == "dagger":
        assert driver is not None
        return _dagger_pool(root, training, driver, expert, n, spec.rollouts or n,
                            config.obs_mode)
    return _perturbation_pool(root, training, spec, expert, n, config.obs_mode)


def _preset_demonstrations(spec: DataSpec) -> bool:
    """Whether the data is (or starts from) the preset's own demonstrations."""
    return spec.kind in ("expert", "dagger") and spec.episodes is None


def expert_collection(training: Training, root: Path) -> CollectConfig:
    """The expert collection ``training``'s data is, or its pool starts from:
    the one-shot episodes, the preset's demonstrations
    (:func:`ltbench.learning.pipeline.demonstrations_config`), or
    ``spec.episodes`` expert episodes; cached under ``root``."""
    from ltbench.core.presets import preset
    from ltbench.data.collect import CollectConfig
    from ltbench.learning.pipeline import (
        DATA_OBS_MODE,
        PLANS,
        data_version,
        demonstrations_config,
    )

    spec, p, seed = training.data, preset(training.preset), training.train_seed
    if _preset_demonstrations(spec):
        return demonstrations_config(training.task, p, seed, training.obs_mode, root=root)
    plan = PLANS[p.name]
    obs = DATA_OBS_MODE if training.obs_mode in ("state", "privileged") else training.obs_mode
    n = spec.episodes or plan.episodes
    if spec.kind == "one_shot":
        return CollectConfig(task=training.task, episodes=n, seed=seed, noise=0.0, obs_mode=obs,
                             control_hz=p.control_hz, mode="one_shot",
                             out=str(root / f"{p.name}-seed{seed}-oneshot-n{n}-{data_version()}"))
    return CollectConfig(task=training.task, episodes=n, seed=seed, noise=plan.noise,
                         obs_mode=obs, control_hz=p.control_hz,
                         out=str(root / f"{p.name}-seed{seed}-noise{plan.noise}-n{n}-"
                                        f"{data_version()}"))


def data_cached(training: Training, root: Path) -> bool:
    """Whether ``training``'s data needs no collection: a dataset path, or an
    expert collection that is complete under ``root`` (a DAgger or
    perturbation pool counts as not cached: its rollouts are not looked up)."""
    from ltbench.data.collect import collected

    if training.data.kind == "path":
        return True
    if training.data.kind not in ("expert", "one_shot"):
        return False
    return collected(expert_collection(training, root))


def _collect(config: CollectConfig) -> Path:
    """One collection, under a lock of its own: two cells that need the same
    dataset collect it once, and cells that need different datasets of the
    same task never wait for each other."""
    from ltbench.data.collect import collect

    out = Path(config.out)
    with _locked(out.parent / f".{config.task.removeprefix('ltbench/')}-{out.name}.lock"):
        report = collect(config)
    return Path(report.path)


def _merged(pool_root: Path, task: str, parts: Callable[[], list[Path]], name: str) -> Path:
    """The pool under ``pool_root``: found, else merged from ``parts()`` (under a lock)."""
    from ltbench.data.merge import merge_datasets

    with _locked(pool_root.parent / f".{task.removeprefix('ltbench/')}-{pool_root.name}.lock"):
        existing = sorted(pool_root.glob(f"ltbench/*/{name}-*"))
        if existing:
            return existing[0]
        return merge_datasets(parts(), pool_root, name=name)


def _perturbation_pool(root: Path, training: Training, spec: DataSpec, expert: Path, n: int,
                       obs_mode: str) -> Path:
    """The expert episodes pooled with perturbed ones (each hook on its own
    seeds, ``spec.perturbed`` episodes in all, a quarter of ``n`` by default)."""
    from ltbench.core.presets import preset
    from ltbench.data.collect import CollectConfig
    from ltbench.learning.pipeline import PLANS, data_version

    p = preset(training.preset)
    noise, seed = PLANS[p.name].noise, training.train_seed
    total = spec.perturbed or max(2, n // 4)
    name = (f"{p.name}-seed{seed}-noise{noise}-n{n}-perturbed{total}-"
            f"{'+'.join(spec.hooks)}-{data_version()}")
    def parts() -> list[Path]:
        out = [expert]
        for i, hook in enumerate(spec.hooks):
            count = max(2, total // len(spec.hooks))
            start = seed + 100_000 * (i + 1)  # collection seeds apart from the expert's
            out.append(_collect(CollectConfig(
                task=training.task, episodes=count, out=str(root / f"{name}-{hook}"),
                seed=start, noise=noise, obs_mode=obs_mode, control_hz=p.control_hz,
                perturb=hook)))
        return out

    return _merged(root / name, training.task, parts, "perturbation-pool")


def _dagger_pool(root: Path, training: Training, checkpoint: Path, expert: Path, demos: int,
                 rollouts: int, obs_mode: str) -> Path:
    """The expert demonstrations pooled with ``rollouts`` DAgger episodes of
    ``training.driver``'s ``checkpoint`` (seeds 500,000 above the demonstrations')."""
    from ltbench.core.presets import preset
    from ltbench.data.collect import CollectConfig
    from ltbench.learning.pipeline import data_version

    driver = training.driver
    assert driver is not None
    p = preset(training.preset)
    name = f"dagger-{driver.dirname}-n{rollouts}-{data_version()}"

    def parts() -> list[Path]:
        return [expert, _collect(CollectConfig(
            task=training.task, episodes=rollouts, out=str(root / name),
            seed=training.train_seed + 500_000, noise=0.0, obs_mode=obs_mode,
            control_hz=p.control_hz, kind="dagger", policy=driver.policy,
            checkpoint=str(checkpoint)))]

    return _merged(root / f"{name}-pool-expert{demos}", training.task, parts, "dagger-pool")


def plan_path(cell: Cell, root: Path) -> Path:
    ident = {"task": cell.task, "mode": cell.mode, "split": cell.split,
             "rule": cell.prefix, "control_hz": cell.control_hz,
             "seeds": list(cell.eval_seeds), "code": plan_code_version()}
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
    return root / "plans" / f"{key}.json"


def cached_plan(cell: Cell, root: Path) -> list[Any] | None:
    from ltbench.evaluation.takeover import Takeover

    path = plan_path(cell, root)
    if not path.exists():
        return None
    return [Takeover(**t) for t in json.loads(path.read_text())["takeovers"]]

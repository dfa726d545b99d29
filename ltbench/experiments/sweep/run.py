"""The sweep's driver (:func:`run_sweep`): refuse a folder that holds another
sweep's rows (:func:`check_folder_spec`), read the rows already there, plan
the expert-prefix takeovers (:func:`takeover_plans`), group the unfinished
cells into jobs by the checkpoint they need (:func:`plan_jobs`) and run
them on a backend (:mod:`ltbench.experiments.sweep.backends`)."""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.core.results import read_rows
from ltbench.experiments.sweep.backends import Progress, run_local, run_ray
from ltbench.experiments.sweep.cache import cached_plan, plan_path
from ltbench.experiments.sweep.jobs import Job, append_jsonl, cpu_seconds
from ltbench.experiments.sweep.spec import Cell, RunOptions, SweepSpec, resume_key
from ltbench.experiments.sweep.versions import code_version


@dataclass(frozen=True)
class SweepResult:
    out: Path
    results: Path
    cells: int
    skipped: int
    episodes: int
    failed: list[str]
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "out": str(self.out), "results": str(self.results)}


def plan_jobs(cells: Sequence[Cell], done: set[tuple[str, ...]], cache: Path,
              probe: bool = False, probe_episodes: int | None = None,
              out: Path | None = None,
              plans: Mapping[str, Sequence[Any]] | None = None) -> list[Job]:
    """Group the unfinished cells by the checkpoint they need (one job each;
    untrained cells one job apiece), each with its missing seeds (a prefix
    cell: its missing takeovers of ``plans``, by cell id), the costliest
    first; probe the checkpoints that ``out`` holds no probe file of."""
    groups: dict[str, list[tuple[Cell, tuple[int, ...], tuple[Any, ...] | None]]] = {}
    for cell in cells:
        takeovers: tuple[Any, ...] | None = None
        if cell.prefix is not None:
            takeovers = tuple(
                t for t in (plans or {}).get(cell.cell_id, ())
                if resume_key(cell.row_identity(t.seed, t.stage_name)) not in done)
            todo = tuple(t.seed for t in takeovers)
        else:
            todo = tuple(s for s in cell.eval_seeds
                         if resume_key(cell.row_identity(s)) not in done)
        if not todo:
            continue
        key = cell.cell_id if cell.training is None else cell.training.key()
        groups.setdefault(key, []).append((cell, todo, takeovers))
    jobs = []
    for g in groups.values():
        training = g[0][0].training
        probed = training is None or (out is not None and
                                      (out / "probes" / f"{training.dirname}.json").exists())
        prefixed = any(t is not None for _, _, t in g)
        jobs.append(Job(cells=tuple(c for c, _, _ in g), todo=tuple(t for _, t, _ in g),
                        cache=str(cache), probe=probe and not probed,
                        probe_episodes=probe_episodes,
                        takeovers=tuple(t for _, _, t in g) if prefixed else ()))
    return sorted(jobs, key=_cost, reverse=True)


def takeover_plans(cells: Sequence[Cell], root: Path, workers: int = 1,
                   log: Callable[[str], None] | None = None) -> dict[str, list[Any]]:
    """The expert-prefix takeovers of each prefix cell, by cell id: one plan
    per task, mode, split, rule and evaluation seeds, shared by every cell
    that asks for it and cached under ``root/plans`` (keyed by those and the
    code of the envs and of the plan), so no rerun records its expert
    episodes again."""
    from ltbench.evaluation.takeover import prefix_plan

    out: dict[str, list[Any]] = {}
    for cell in cells:
        if cell.prefix is None:
            continue
        plan = cached_plan(cell, root)
        if plan is None:
            if log is not None:
                log(f"sweep: recording the expert's episodes of {cell.task} ({cell.mode}) "
                    f"for the takeover plan ({len(cell.eval_seeds)} seeds)")
            t0 = cpu_seconds()
            plan = prefix_plan(cell.task, cell.eval_seeds, control_hz=cell.control_hz,
                               mode=cell.mode, which=cell.prefix, split=cell.split,
                               workers=workers)
            path = plan_path(cell, root)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"cpu_s": round(cpu_seconds() - t0, 3),
                                       "takeovers": [asdict(t) for t in plan]}, indent=1))
            os.replace(tmp, path)
        out[cell.cell_id] = plan
    return out


def _cost(job: Job) -> tuple[int, int, int]:
    """Longest first (trained, then by context length, then by episodes), so
    that the pool's tail is short."""
    training = job.training
    return (training is not None, 0 if training is None else training.context_length,
            job.episodes)


CELL_FIELDS = ("policies", "tasks", "modes", "perturbations", "context_lengths",
               "train_seeds", "episodes", "probe", "variants")
"""Spec fields whose change adds (or leaves out) cells: a rerun into a sweep
folder may change them with ``add_cells``. Any other field (the preset,
training steps, data, seeds, split, takeover rule) changes what the rows
already there mean, and is refused whatever is asked."""
SPEC_FILE = "spec.json"


def _without_added_fields(old: Any, new: Any) -> Any:
    """``new`` less the fields that ``old`` (a folder's spec, written by an
    earlier version) lacks and that ``new`` leaves unset (None): a field added
    later, at the value that keeps the old spec's meaning (a data spec's
    ``driver`` and ``rollouts``, say), is no difference."""
    if not (isinstance(old, dict) and isinstance(new, dict)):
        return new
    return {k: _without_added_fields(old.get(k), v) for k, v in new.items()
            if k in old or v is not None}


def check_folder_spec(folder: Path, spec: SweepSpec, add_cells: bool = False) -> None:
    """Refuse to run ``spec`` into a folder that holds another sweep's rows.

    The folder's first run wrote its spec to :data:`SPEC_FILE`. A spec that
    differs from it is refused (:class:`ConfigError`, naming the fields),
    unless ``add_cells`` and every differing field is in :data:`CELL_FIELDS`
    (a variant already in the folder must stay as it was)."""
    path = folder / SPEC_FILE
    if not path.exists():
        return
    old = json.loads(path.read_text())
    new = _without_added_fields(old, json.loads(json.dumps(spec.as_dict(), sort_keys=True,
                                                             default=str)))
    differ = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if add_cells:
        changed = [name for name, v in old.get("variants", {}).items()
                   if name in new.get("variants", {}) and new["variants"][name] != v]
        differ = [k for k in differ if k not in CELL_FIELDS] + [f"variants.{n}" for n in changed]
    if differ:
        shown = ", ".join(f"{k} ({old.get(k)!r} there, {new.get(k)!r} here)"
                          if not k.startswith("variants.") else k for k in differ)
        raise ConfigError(
            f"{folder} holds the rows of another sweep: {shown} differ; write to another "
            "folder" + ("" if add_cells else ", or add cells with --add-cells"))


def env_threads(backend: str, workers: int, jobs: int) -> int:
    """Threads that step each job's takeover environments: the cores this
    process may use, shared among the jobs that run at once (local backend),
    one on Ray (each task holds one CPU).

    The rule is measured (README, "ltbench bench"): the environments'
    physics runs outside Python's GIL, so a job alone on two cores plays its
    batched takeovers faster with its environments stepped in two threads,
    while two jobs side by side already fill both cores with one thread
    each. Training keeps one torch thread either way."""
    if backend != "local":
        return 1
    at_once = max(1, min(workers, jobs))
    return max(1, len(os.sched_getaffinity(0)) // at_once)


def run_sweep(spec: SweepSpec, out: str | os.PathLike[str], *, backend: str = "local",
              workers: int = 2, address: str | None = None, cache: str | None = None,
              progress: bool = True, log: Callable[[str], None] | None = None,
              add_cells: bool = False, check_spec: bool = True) -> SweepResult:
    """Run every unfinished cell of ``spec``; rows go to ``out/results.csv``.

    A folder that holds another sweep's rows is refused
    (:func:`check_folder_spec`; ``check_spec=False`` for a caller that
    checks the folder itself, as ``ltbench reproduce`` does per experiment)."""
    from ltbench.learning.pipeline import cache_root

    RunOptions(str(out), backend, address, workers)  # checks them
    t0 = time.perf_counter()
    folder = Path(out)
    if check_spec:
        check_folder_spec(folder, spec, add_cells)
    folder.mkdir(parents=True, exist_ok=True)
    if check_spec and not (folder / SPEC_FILE).exists():
        (folder / SPEC_FILE).write_text(json.dumps(spec.as_dict(), indent=1, sort_keys=True,
                                                   default=str))
    results = folder / "results.csv"
    cells = spec.cells()
    done = {resume_key(r) for r in read_rows(results)}
    root = Path(cache).resolve() if cache else cache_root().resolve()
    plans = takeover_plans(cells, root, workers, log)
    jobs = plan_jobs(cells, done, root, spec.probe, spec.probe_episodes, folder, plans)
    threads = env_threads(backend, workers, len(jobs))
    jobs = [replace(job, env_threads=threads) for job in jobs]
    append_jsonl(folder / "sweeps.jsonl", [{
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "backend": backend, "workers": workers,
        "env_threads": threads,
        "code_version": code_version(), "spec": spec.as_dict(),
        "cells": [c.cell_id for c in cells]}])
    todo_cells = sum(len(j.cells) for j in jobs)
    episodes = sum(j.episodes for j in jobs)
    if log is not None:
        log(f"sweep: {len(cells)} cells, {len(cells) - todo_cells} already complete; "
            f"{episodes} episodes to play in {len(jobs)} jobs on the {backend} backend")
    bars = Progress(todo_cells, episodes, results, progress)
    try:
        if not jobs:
            failed: list[str] = []
        elif backend == "ray":
            failed = run_ray(jobs, folder, workers, address, bars)
        else:
            failed = run_local(jobs, folder, workers, bars)
    finally:
        bars.close()
    return SweepResult(folder, results, len(cells), len(cells) - todo_cells, episodes, failed,
                       time.perf_counter() - t0)

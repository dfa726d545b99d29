"""What one worker does (:func:`run_job`): train (or take from the cache) one
checkpoint, probe it, play its cells' missing episodes, and send each row
and cell record where its :class:`Sink` says: into the sweep folder, or
back to the driver (Ray)."""

from __future__ import annotations

import fcntl
import inspect
import json
import os
import platform
import resource
import time
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ltbench.core.results import append_rows
from ltbench.experiments.sweep.cache import MARKER, ensure_data, ensure_trained
from ltbench.experiments.sweep.spec import PROBE_ENTRY, Cell, Training

PREFIX_ENVS = 4
"""Environments a prefix cell's takeovers play in, batched through the policy."""


@dataclass(frozen=True)
class Job:
    """What one worker does: train (or reuse) one checkpoint, evaluate its cells."""

    cells: tuple[Cell, ...]
    todo: tuple[tuple[int, ...], ...]
    """Per cell, the evaluation seeds still to play."""
    cache: str
    probe: bool = False
    probe_episodes: int | None = None
    takeovers: tuple[tuple[Any, ...] | None, ...] = ()
    """Per prefix cell, the takeovers (:class:`ltbench.evaluation.takeover.Takeover`) still
    to play, one per ``todo`` entry; ``None`` for a cell of full episodes."""
    env_threads: int = 1
    """Threads that step the takeovers' environments (:func:`env_threads`)."""

    @property
    def training(self) -> Training | None:
        return self.cells[0].training

    @property
    def episodes(self) -> int:
        return sum(map(len, self.todo))

    def cell_takeovers(self, index: int) -> tuple[Any, ...] | None:
        return self.takeovers[index] if self.takeovers else None


@dataclass
class Outcome:
    """What a job sends back: its cell records, probe results and, where the
    worker could not write them itself (Ray), its rows."""

    records: list[dict[str, Any]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    probes: dict[str, Any] = field(default_factory=dict)


class Sink:
    """Where a job's output goes: the sweep folder itself (``out``), or memory;
    with ``rows`` (a Ray queue the driver drains), each row goes there as its
    episode ends, so that a worker killed mid-job loses none it had played."""

    def __init__(self, out: str | None, rows: Any = None) -> None:
        self.out = None if out is None else Path(out)
        self.rows = rows
        self.outcome = Outcome()

    def row(self, row: dict[str, Any]) -> None:
        if self.out is not None:
            append_rows(self.out / "results.csv", [row])
        elif self.rows is not None:
            self.rows.put(row)
        else:
            self.outcome.rows.append(row)

    def record(self, record: dict[str, Any]) -> None:
        self.outcome.records.append(record)  # small; the driver reads the failures
        if self.out is not None:
            append_jsonl(self.out / "cells.jsonl", [record])

    def probe(self, name: str, doc: Any) -> str:
        if self.out is None:
            self.outcome.probes[name] = doc
        else:
            write_probe(self.out, name, doc)
        return f"probes/{name}.json"


def append_jsonl(path: Path, records: Iterable[Mapping[str, Any]]) -> None:
    """Append JSON lines atomically (``O_APPEND`` under ``flock``, then fsync)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r, sort_keys=True, default=str) + "\n" for r in records)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def write_probe(out: Path, name: str, doc: Any) -> None:
    folder = out / "probes"
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    os.replace(tmp, folder / f"{name}.json")


def worker_identity(backend: str) -> dict[str, Any]:
    """The process running a job: backend, pid, host, and Ray's view of it."""
    ident: dict[str, Any] = {"backend": backend, "pid": os.getpid(),
                             "hostname": platform.node()}
    if backend == "ray":
        import ray

        ctx = ray.get_runtime_context()
        ident.update(ray_worker_id=ctx.get_worker_id(), ray_node_id=ctx.get_node_id(),
                     ray_worker_process=ctx.worker.mode == ray.WORKER_MODE)
    return ident


def run_job(job: Job, out: str | None, backend: str = "local", rows: Any = None) -> Outcome:
    """Train (or reuse) the job's checkpoint, probe it, play its missing episodes.

    ``out`` is the sweep folder to write into, or ``None`` to send everything
    back in the :class:`Outcome` (each row through ``rows`` where given,
    :class:`Sink`). A failure is recorded for each of the job's cells, never
    raised."""
    import torch

    torch.set_num_threads(1)
    os.environ["LTBENCH_CACHE"] = job.cache
    sink = Sink(out, rows)
    ident = worker_identity(backend)
    started, cpu = time.time(), cpu_seconds()
    checkpoint: Path | None = None
    trained = False
    probe: str | None = None
    try:
        if job.training is not None:
            root = Path(job.cache) / "checkpoints"
            if not (root / job.training.dirname / MARKER).exists():
                # the demonstrations first, so that their cost is counted apart:
                # every cell of the task and training seed shares them
                ensure_data(job.training, root.parent / "datasets")
                ident["data_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
            checkpoint, trained = ensure_trained(job.training, root)
    except Exception as err:  # recorded; the sweep goes on
        for cell in job.cells:
            sink.record(_record(cell, ident, started, [], checkpoint, trained, None, err))
        return sink.outcome
    ident["train_s"] = round(time.time() - started, 3)
    ident["train_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
    if job.probe and job.training is not None and checkpoint is not None:
        t0 = time.time()
        try:
            doc = run_probe(job.cells[0], checkpoint, job.training, job.probe_episodes)
        except Exception as err:  # a failed probe is recorded; evaluation goes on
            doc = {"error": f"{type(err).__name__}: {err}"}
        probe = sink.probe(job.training.dirname, doc)
        ident["probe_s"] = round(time.time() - t0, 3)
        ident["probe_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
    for k, (cell, todo) in enumerate(zip(job.cells, job.todo, strict=True)):
        t0, played = time.time(), []
        error: BaseException | None = None
        try:
            for row in evaluate(cell, checkpoint, todo, job.cell_takeovers(k),
                                env_threads=job.env_threads):
                sink.row(row)
                played.append(row["eval_seed"])
        except Exception as err:  # recorded; the sweep goes on
            error = err
        ident["eval_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
        sink.record(_record(cell, ident, t0, played, checkpoint, trained, probe, error))
        trained = False  # the job's first record carries the training (and probe) time
        ident = {**ident, "train_s": 0.0, "probe_s": 0.0, "train_cpu_s": 0.0,
                 "probe_cpu_s": 0.0, "data_cpu_s": 0.0}
    return sink.outcome


def cpu_seconds() -> float:
    """CPU time (user and system) of this process and its finished children:
    what a cell costs on a shared machine, where wall time says little."""
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                          resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _record(cell: Cell, ident: Mapping[str, Any], started: float, played: list[int],
            checkpoint: Path | None, trained: bool, probe: str | None,
            error: BaseException | None) -> dict[str, Any]:
    return {
        "cell": cell.cell_id, **cell.row_identity(0), "eval_seed": None,
        "preset": cell.preset, "control_hz": cell.control_hz,
        "eval_seeds": played, "status": "error" if error else "ok",
        "error": None if error is None else f"{type(error).__name__}: {error}",
        "training_key": None if cell.training is None else cell.training.key(),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "trained": trained, "probe": probe, "eval_s": round(time.time() - started, 3),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **ident,
    }


def _runs(seeds: Sequence[int]) -> Iterator[tuple[int, int]]:
    """Contiguous runs of sorted seeds as ``(first, count)``."""
    ordered = sorted(seeds)
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        yield ordered[i], j - i + 1
        i = j + 1


def evaluate(cell: Cell, checkpoint: Path | None, seeds: Sequence[int],
             takeovers: Sequence[Any] | None = None, env_threads: int = 1,
             ) -> Iterator[dict[str, Any]]:
    """One results row per episode of ``cell`` on ``seeds``, as each finishes
    (with ``takeovers``, one per expert-prefix takeover instead, their
    environments stepped in ``env_threads`` threads, one with images).

    Episode ``s`` depends on its seed alone (the environment and the policy
    are reseeded at every reset), so playing a subset after a kill gives the
    rows an uninterrupted run would have."""
    from ltbench.core.results import provenance
    from ltbench.evaluation.rollout import episode_row, run_episodes
    from ltbench.evaluation.vector import run_prefix_episodes

    kwargs: dict[str, Any] = dict(cell.eval_options)
    if checkpoint is not None:
        kwargs["checkpoint"] = str(checkpoint)
    if takeovers is not None:
        for r in run_prefix_episodes(cell.task, cell.policy, list(takeovers),
                                     num_envs=PREFIX_ENVS,
                                     env_threads=1 if "rgb" in cell.obs_mode else env_threads,
                                     mode=cell.mode,
                                     obs_mode=cell.obs_mode,
                                     perturb=cell.perturbation or None,
                                     env_kwargs={"control_hz": cell.control_hz},
                                     policy_kwargs=kwargs):
            row = episode_row(r, cell.perturbation, context_length=cell.context_length,
                              train_seed=cell.train_seed, preset=cell.preset,
                              train_steps=cell.setting["train_steps"])
            yield {**provenance(), **row, "policy": cell.label}
        return
    for first, count in _runs(seeds):
        for r in run_episodes(cell.task, cell.policy, seed=first, episodes=count,
                              mode=cell.mode, obs_mode=cell.obs_mode,
                              perturb=cell.perturbation or None,
                              env_kwargs={"control_hz": cell.control_hz},
                              policy_kwargs=kwargs, split=cell.split):
            row = episode_row(r, cell.perturbation, context_length=cell.context_length,
                              train_seed=cell.train_seed, preset=cell.preset,
                              train_steps=cell.setting["train_steps"])
            yield {**provenance(), **row, "policy": cell.label}


def run_probe(cell: Cell, checkpoint: Path, training: Training, episodes: int | None = None,
              entry: str = PROBE_ENTRY) -> Any:
    """Call the probe entry with the keyword arguments it declares (the seam
    the memory probe plugs into; see the module docstring) and return its
    result as JSON-ready data: a mapping as it is, else its ``document``."""
    from ltbench.core.registry import load_attr

    fn = load_attr(entry)
    offered: dict[str, Any] = {
        "task": cell.task, "checkpoint": str(checkpoint), "mode": cell.mode,
        "obs_mode": cell.obs_mode, "control_hz": cell.control_hz, "preset": cell.preset,
        "context_length": cell.context_length, "seed": cell.eval_seeds[0],
        "train_seed": training.train_seed, "episodes": episodes}
    params = inspect.signature(fn).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    result = fn(**{k: v for k, v in offered.items()
                   if (takes_all or k in params) and v is not None})
    if isinstance(result, Mapping):
        return dict(result)
    document = getattr(result, "document", None)
    return dict(document) if isinstance(document, Mapping) else {"result": repr(result)}

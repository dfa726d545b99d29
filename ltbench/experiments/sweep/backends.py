"""Where a sweep's jobs run. ``local``: a process pool of ``spawn``-started
workers that die with the parent, each writing its rows as its episodes
finish. ``ray``: one Ray task per job, whose rows travel to the driver on a
Ray queue as their episodes end, and the driver writes them. Both count
their progress in :class:`Progress` (:mod:`ltbench.experiments.sweep`)."""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ltbench.core.processes import WATCH_S, die_with_parent
from ltbench.core.results import append_rows
from ltbench.experiments.sweep.jobs import Job, Outcome, append_jsonl, run_job, write_probe


class Progress:
    """Bars over cells and episodes; episodes counted from rows as they land."""

    def __init__(self, cells: int, episodes: int, results: Path, enabled: bool) -> None:
        from tqdm import tqdm

        self.cells = tqdm(total=cells, desc="cells", unit="cell", file=sys.stderr,
                          disable=not enabled, position=0)
        self.episodes = tqdm(total=episodes, desc="episodes", unit="ep", file=sys.stderr,
                             disable=not enabled, position=1)
        self.results = results
        self.offset = results.stat().st_size if results.exists() else 0

    def poll(self) -> None:
        """Count the rows appended since the last poll (local workers write them)."""
        if not self.results.exists():
            return
        with self.results.open("rb") as f:
            f.seek(self.offset)
            chunk = f.read()
        self.offset += len(chunk)
        header = 1 if chunk.startswith(b"task,") else 0
        self.episodes.update(max(0, chunk.count(b"\n") - header))

    def close(self) -> None:
        self.poll()
        self.cells.close()
        self.episodes.close()


def run_local(jobs: Sequence[Job], out: Path, workers: int, bars: Progress) -> list[str]:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    failed: list[str] = []
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx,
                             initializer=_init_local_worker, initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(run_job, job, str(out), "local"): job for job in jobs}
        while pending:
            done, _ = wait(list(pending), timeout=WATCH_S, return_when=FIRST_COMPLETED)
            bars.poll()
            for future in done:
                job = pending.pop(future)
                try:
                    failed += _failed(future.result().records)
                except Exception as err:  # the worker died: every cell of the job failed
                    failed += [f"{c.cell_id}: {type(err).__name__}: {err}" for c in job.cells]
                bars.cells.update(len(job.cells))
    return failed


def _init_local_worker(parent: int) -> None:
    die_with_parent(parent)
    import torch

    torch.set_num_threads(1)


def run_ray(jobs: Sequence[Job], out: Path, workers: int, address: str | None,
             bars: Progress) -> list[str]:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    own = not ray.is_initialized()
    if own and address:
        ray.init(address=address, log_to_driver=False)
    elif own:
        ray.init(num_cpus=workers, _node_ip_address="127.0.0.1", include_dashboard=False,
                 log_to_driver=False)
    from ray.util.queue import Queue

    failed: list[str] = []
    try:
        rows = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        pending = {task.remote(job, rows): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=WATCH_S)
            _drain(rows, out)  # the rows of the episodes played so far
            for ref in ready:
                job = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as err:  # the task died: every cell of the job failed
                    failed += [f"{c.cell_id}: {type(err).__name__}: {err}" for c in job.cells]
                else:
                    _drain(rows, out)  # the job's last rows came before its return
                    _write_outcome(out, outcome)
                    failed += _failed(outcome.records)
                bars.cells.update(len(job.cells))
            bars.poll()
        _drain(rows, out)
    finally:
        if own:
            ray.shutdown()
    return failed


def _ray_job(job: Job, rows: Any) -> Outcome:
    """The Ray task: the job, run in a Ray worker; each row is put on the
    driver's queue ``rows`` as its episode ends, the rest sent back."""
    return run_job(job, None, backend="ray", rows=rows)


def _drain(rows: Any, out: Path) -> None:
    """Append the rows waiting on the Ray queue to the sweep's results."""
    waiting = rows.qsize()
    if waiting:
        append_rows(out / "results.csv", rows.get_nowait_batch(waiting))


def _write_outcome(out: Path, outcome: Outcome) -> None:
    if outcome.rows:
        append_rows(out / "results.csv", outcome.rows)
    for name, doc in outcome.probes.items():
        write_probe(out, name, doc)
    if outcome.records:  # only a job that ran without the sweep folder sends rows back
        append_jsonl(out / "cells.jsonl", outcome.records)


def _failed(records: Iterable[Mapping[str, Any]]) -> list[str]:
    return [f"{r['cell']}: {r['error']}" for r in records if r.get("status") == "error"]

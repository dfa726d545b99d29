"""``ltbench sweep --dry-run``: what :func:`~ltbench.experiments.sweep.run.run_sweep`
would play, cell by cell, and its CPU minutes predicted from the costs
measured in ``cells.jsonl`` files (:func:`measured_costs`)."""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ltbench.core.results import read_rows
from ltbench.experiments.sweep.cache import MARKER, cached_plan, data_cached
from ltbench.experiments.sweep.run import check_folder_spec
from ltbench.experiments.sweep.spec import SweepSpec, resume_key


def cost_key(record: Mapping[str, Any]) -> tuple[str, ...]:
    """What a measured cost is looked up by: preset, task, mode, policy label,
    context length and whether the cell played takeovers."""
    cell = str(record.get("cell", ""))
    return (str(record.get("preset", "")), str(record.get("task", "")),
            str(record.get("mode", "")), str(record.get("policy", "")),
            str(record.get("context_length", "")), str("|prefix:" in cell))


COLLECTED_S = 1.0
"""A record whose ``data_cpu_s`` is at least this collected its data; one
below it found the data in the cache (0.07 s measured, a collection minutes)."""


def measured_costs(paths: Iterable[Path]) -> dict[tuple[str, ...], dict[str, float]]:
    """Mean measured CPU seconds per cost key from ``cells.jsonl`` files:
    ``train`` (of the records that trained), ``data`` (that collected their
    data, :data:`COLLECTED_S`; where none of a key's did, any collection of
    the same preset, task and mode: the demonstrations are the task's, not
    the policy's), ``probe`` (that probed) and ``eval`` per evaluation seed
    played."""
    sums: dict[tuple[str, ...], dict[str, list[float]]] = {}
    collections: dict[tuple[str, ...], list[float]] = {}
    for path in paths:
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line
            if r.get("status") != "ok" or "eval_cpu_s" not in r:
                continue
            d = sums.setdefault(cost_key(r), {k: [] for k in ("data", "train", "probe", "eval")})
            if r.get("trained"):
                d["train"].append(float(r.get("train_cpu_s", 0.0)))
                if float(r.get("data_cpu_s", 0.0)) >= COLLECTED_S:
                    d["data"].append(float(r["data_cpu_s"]))
                    collections.setdefault(cost_key(r)[:3], []).append(d["data"][-1])
            if r.get("probe_cpu_s"):
                d["probe"].append(float(r["probe_cpu_s"]))
            seeds = len(set(r.get("eval_seeds") or []))
            if seeds:
                d["eval"].append(float(r["eval_cpu_s"]) / seeds)
    for key, d in sums.items():
        if not d["data"]:
            d["data"] = collections.get(key[:3], [])
    return {k: {f: sum(v) / len(v) for f, v in d.items() if v} for k, d in sums.items()}


def dry_run(spec: SweepSpec, out: str | os.PathLike[str], cache: str | None = None,
            costs: Sequence[str | os.PathLike[str]] = ()) -> dict[str, Any]:
    """What :func:`run_sweep` would play, and its predicted CPU minutes.

    Each cell: whether its checkpoint is cached, how many evaluation seeds
    are still to play (a prefix cell: the seeds of its takeovers not yet in
    the results; while its plan is not recorded, its seeds without a takeover
    row), and its cost
    from the measured costs of the same preset, task, mode, policy and
    context length (``cells.jsonl`` of ``out`` and of each of ``costs``, a
    file or a folder searched for them): training unless cached, with its
    data's collection unless that is cached too
    (:func:`~ltbench.experiments.sweep.cache.data_cached`; once per
    dataset), the probe unless done, and evaluation per seed.
    Nothing is trained, recorded or written."""
    from ltbench.learning.pipeline import cache_root

    folder = Path(out)
    check_folder_spec(folder, spec, add_cells=True)
    root = Path(cache).resolve() if cache else cache_root().resolve()
    datasets = root / "datasets"
    files = [folder / "cells.jsonl"]
    for c in map(Path, costs):
        files += sorted(c.rglob("cells.jsonl")) if c.is_dir() else [c]
    files = list(dict.fromkeys(f.resolve() for f in files))  # each file once
    measured = measured_costs(files)
    rows_there = read_rows(folder / "results.csv")
    done = {resume_key(r) for r in rows_there}
    # without its plan, a prefix cell's seed counts as played when it has any takeover row
    taken = {resume_key({**r, "takeover_stage": "", "prefix": ""}) for r in rows_there
             if r["prefix"]}
    rows, seen_training, seen_data = [], set(), set()
    for cell in spec.cells():
        if cell.prefix is not None:
            plan = cached_plan(cell, root)
            todo = (sorted({t.seed for t in plan if resume_key(cell.row_identity(
                t.seed, t.stage_name)) not in done}) if plan is not None
                    else [s for s in cell.eval_seeds
                          if resume_key(cell.row_identity(s)) not in taken])
        else:
            plan = None
            todo = [s for s in cell.eval_seeds if resume_key(cell.row_identity(s)) not in done]
        key = cost_key({"preset": cell.preset, "task": cell.task, "mode": cell.mode,
                        "policy": cell.label, "context_length": cell.context_length,
                        "cell": cell.cell_id})
        cost = measured.get(key)
        training = cell.training
        cached = training is not None and (root / "checkpoints" / training.dirname /
                                           MARKER).exists()
        probed = training is None or not spec.probe or (
            folder / "probes" / f"{training.dirname}.json").exists()
        # a cell with nothing to play gets no job: neither trained nor probed
        first = bool(todo) and training is not None and training.key() not in seen_training
        train = first and not cached
        probe = first and not probed
        minutes: float | None = None
        if not (todo or train or probe):
            minutes = 0.0
        elif cost is not None:
            seconds = cost.get("eval", 0.0) * len(todo)
            if train:
                assert training is not None
                seconds += cost.get("train", 0.0)
                data_key = (training.task, training.train_seed, json.dumps(
                    training.data.identity(), sort_keys=True, default=str))
                if data_key not in seen_data and not data_cached(training, datasets):
                    seconds += cost.get("data", 0.0)  # collected once for the task's trainings
                seen_data.add(data_key)
            if probe:
                seconds += cost.get("probe", 0.0)
            minutes = seconds / 60
        if training is not None:
            seen_training.add(training.key())
        rows.append({"cell": cell.cell_id, "checkpoint_cached": cached,
                     "seeds_to_play": len(todo), "takeover_plan": None if plan is None
                     else len(plan), "predicted_cpu_minutes": minutes})
    known = [r["predicted_cpu_minutes"] for r in rows if r["predicted_cpu_minutes"] is not None]
    return {"cells": rows, "unmeasured": sum(r["predicted_cpu_minutes"] is None for r in rows),
            "predicted_cpu_minutes": sum(known), "cost_files": [str(f) for f in files
                                                                 if f.exists()]}


def render_dry_run(doc: Mapping[str, Any]) -> str:
    """The dry run as a table, one line per cell, and its total."""
    lines = [f"{'cell':<58} {'cached':>6} {'to play':>7} {'CPU min':>8}"]
    for r in doc["cells"]:
        m = r["predicted_cpu_minutes"]
        lines.append(f"{r['cell']:<58} {'yes' if r['checkpoint_cached'] else 'no':>6} "
                     f"{r['seeds_to_play']:>7} {'?' if m is None else f'{m:.1f}':>8}")
    total = f"predicted: {doc['predicted_cpu_minutes']:.1f} CPU minutes"
    if doc["unmeasured"]:
        total += (f", plus {doc['unmeasured']} cells without a measured cost of the same "
                  "preset, task, mode, policy and context length (?)")
    sources = ", ".join(doc["cost_files"]) or "none"
    return "\n".join([*lines, total, f"measured costs from: {sources}"])

"""``ltbench sweep``: a sweep (:mod:`ltbench.experiments.sweep`) from a TOML file
and flags, each flag overriding the file's key; ``--dry-run`` predicts its
cost and runs nothing. The run and dry-run flags are shared with
``ltbench reproduce`` (:mod:`ltbench.cli.reproduce`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ltbench.cli.arguments import csv_list, positive_int
from ltbench.core.errors import ConfigError
from ltbench.core.presets import PRESETS
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.experiments.sweep.costs import dry_run, render_dry_run
from ltbench.experiments.sweep.run import run_sweep
from ltbench.experiments.sweep.spec import (
    BACKENDS,
    DEFAULT_SPLIT,
    PROBE_ENTRY,
    RunOptions,
    SweepSpec,
    load_config,
    spec_from_mapping,
)

FLAG_KEYS = ("policies", "tasks", "modes", "perturbations", "context_lengths", "train_seeds",
             "episodes", "preset", "steps", "eval_seed", "split", "out", "backend", "address",
             "workers")
"""The sweep keys a flag of the same name (``--context-lengths`` for
``context_lengths``) overrides."""


def add_sweep_flags(p: argparse.ArgumentParser) -> None:
    """The spec's flags (each overrides the config file's key)."""
    p.add_argument("--policies", type=csv_list(str), default=None, metavar="A,B")
    p.add_argument("--tasks", type=csv_list(str), default=None, metavar="A,B")
    p.add_argument("--modes", type=csv_list(str), default=None, metavar="A,B")
    p.add_argument("--perturbations", type=csv_list(str), default=None, metavar="A,B",
                   help="hook names; 'none' for no perturbation")
    p.add_argument("--context-lengths", type=csv_list(int), default=None, metavar="4,16,64")
    p.add_argument("--train-seeds", type=csv_list(int), default=None, metavar="0,1,2")
    p.add_argument("--episodes", type=positive_int, default=None, help="per cell")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS))
    p.add_argument("--steps", type=positive_int, default=None,
                   help="training steps (default: the preset's)")
    p.add_argument("--eval-seed", type=int, default=None,
                   help=f"first evaluation seed (default {EVAL_SEED_START})")
    p.add_argument("--split", default=None, choices=["train", "test"],
                   help=f"evaluation configurations (default {DEFAULT_SPLIT})")


def add_run_flags(p: argparse.ArgumentParser) -> None:
    """Where and how a sweep runs (``ltbench sweep`` and ``ltbench reproduce``)."""
    p.add_argument("--out", default=None, metavar="DIR", help="results.csv goes here")
    p.add_argument("--backend", default=None, choices=BACKENDS)
    p.add_argument("--address", default=None, help="a Ray cluster's address (backend ray)")
    p.add_argument("--workers", type=positive_int, default=None, help="parallel workers")
    p.add_argument("--cache", default=None, metavar="DIR",
                   help="checkpoint and dataset cache (default $LTBENCH_CACHE or "
                        "~/.cache/ltbench)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")


def add_dry_run_flags(p: argparse.ArgumentParser) -> None:
    """``--dry-run`` and ``--costs`` (``ltbench sweep`` and ``ltbench reproduce``)."""
    p.add_argument("--dry-run", action="store_true",
                   help="list the cells it would play and predict their CPU minutes from "
                        "measured costs; run nothing")
    p.add_argument("--costs", action="append", default=None, metavar="PATH",
                   help="with --dry-run: cells.jsonl files, or folders holding them, whose "
                        "measured costs predict (default: results/ when it exists)")


def cost_sources(args: argparse.Namespace) -> list[str]:
    """``--costs``, or ``results/`` where the current folder has one."""
    if args.costs is not None:
        return list(args.costs)
    return ["results"] if Path("results").is_dir() else []


def register_sweep(subparsers: Any) -> None:
    """Add ``ltbench sweep``."""
    p = subparsers.add_parser("sweep", help="train and evaluate policies x tasks x context "
                                            "lengths x seeds; one CSV row per episode")
    p.add_argument("config", nargs="?", default=None, metavar="CONFIG.toml")
    add_sweep_flags(p)
    add_run_flags(p)
    p.add_argument("--probe", action="store_true", default=None,
                   help=f"run the memory probe ({PROBE_ENTRY}) on every trained cell")
    p.add_argument("--json", action="store_true", help="print the result as one JSON document")
    add_dry_run_flags(p)
    p.add_argument("--add-cells", action="store_true",
                   help="run into a folder holding another sweep's rows when only its cells "
                        "differ (policies, tasks, context lengths, seeds, ...)")
    p.set_defaults(func=cmd_sweep)


def spec_from_args(args: argparse.Namespace) -> tuple[SweepSpec, RunOptions]:
    """The sweep of ``CONFIG.toml`` (if given) with the flags' keys over it."""
    doc: dict[str, Any] = load_config(args.config) if args.config else {}
    for key in FLAG_KEYS:
        value = getattr(args, key, None)
        if value is not None:
            doc[key] = value
    if getattr(args, "probe", None):
        doc["probe"] = True
    if "policies" not in doc:
        raise ConfigError("a sweep needs policies: give CONFIG.toml or --policies")
    return spec_from_mapping(doc)


def cmd_sweep(args: argparse.Namespace) -> int:
    spec, run = spec_from_args(args)
    if args.dry_run:
        doc = dry_run(spec, run.out, cache=args.cache, costs=cost_sources(args))
        print(json.dumps(doc) if args.json else render_dry_run(doc))
        return 0
    result = run_sweep(spec, run.out, backend=run.backend, workers=run.workers,
                       address=run.address, cache=args.cache, add_cells=args.add_cells,
                       progress=not (args.json or args.no_progress),
                       log=None if args.json else lambda m: print(m, file=sys.stderr))
    if args.json:
        print(json.dumps(result.as_dict()))
    else:
        print(f"{result.cells} cells ({result.skipped} already complete), {result.episodes} "
              f"episodes played in {result.wall_s:.0f} s; results: {result.results}")
        for line in result.failed:
            print(f"failed: {line}", file=sys.stderr)
    return 1 if result.failed else 0

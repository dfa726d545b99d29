"""``ltbench reproduce``: one of the paper's experiments
(:mod:`ltbench.experiments.reproduce`), scaled by a preset, with the run and
dry-run flags of ``ltbench sweep``."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from ltbench.cli.arguments import csv_list, positive_int
from ltbench.cli.sweep import add_dry_run_flags, add_run_flags, cost_sources
from ltbench.core.presets import PRESETS
from ltbench.experiments.reproduce import (
    EXPERIMENTS,
    REPRODUCE_STEPS,
    Overrides,
    reproduce,
    reproduce_dry_run,
)
from ltbench.experiments.sweep.costs import render_dry_run


def register_reproduce(subparsers: Any) -> None:
    """Add ``ltbench reproduce``."""
    p = subparsers.add_parser("reproduce", help="one of the paper's experiments, scaled by a "
                                                "preset: results, report, the paper's numbers")
    p.add_argument("experiment", choices=EXPERIMENTS)
    p.add_argument("--preset", default="tiny", choices=sorted(PRESETS))
    p.add_argument("--tasks", type=csv_list(str), default=None, metavar="A,B",
                   help="narrow the experiment to these tasks")
    add_run_flags(p)
    g = p.add_argument_group("shrinking (smoke runs; each keeps the preset's by default)")
    g.add_argument("--steps", type=positive_int, default=None,
                   help=f"training steps (default: {REPRODUCE_STEPS['tiny']:,} at tiny, "
                        "the preset's plan otherwise)")
    g.add_argument("--episodes", type=positive_int, default=None, help="per cell")
    g.add_argument("--policies", type=csv_list(str), default=None, metavar="A,B",
                   help="only these of the experiment's policies")
    g.add_argument("--demo-episodes", type=positive_int, default=None,
                   help="expert demonstrations per training (at least 2)")
    g.add_argument("--context-lengths", type=csv_list(int), default=None, metavar="4,16")
    g.add_argument("--train-seeds", type=csv_list(int), default=None, metavar="0,1,2")
    g.add_argument("--no-probe", dest="probe", action="store_false", default=None,
                   help="skip the memory probe")
    g.add_argument("--probe-episodes", type=positive_int, default=None,
                   help="held-out expert episodes per memory probe")
    g.add_argument("--dagger-episodes", type=positive_int, default=None,
                   help="DAgger episodes per driving policy")
    p.add_argument("--json", action="store_true", help="print the result as one JSON document")
    add_dry_run_flags(p)
    p.set_defaults(func=cmd_reproduce)


def cmd_reproduce(args: argparse.Namespace) -> int:
    overrides = Overrides(steps=args.steps, episodes=args.episodes,
                          policies=None if args.policies is None else tuple(args.policies),
                          demo_episodes=args.demo_episodes, context_lengths=args.context_lengths,
                          train_seeds=args.train_seeds, probe=args.probe,
                          probe_episodes=args.probe_episodes,
                          dagger_episodes=args.dagger_episodes)
    out = args.out or f"reproduce_{args.experiment}_{args.preset}"
    if args.dry_run:
        doc = reproduce_dry_run(args.experiment, args.preset, out, tasks=args.tasks,
                                overrides=overrides, cache=args.cache,
                                costs=cost_sources(args))
        print(json.dumps(doc) if args.json else "\n".join(
            [render_dry_run(doc), *(f"gap: {g}" for g in doc["gaps"])]))
        return 0
    result = reproduce(args.experiment, args.preset, out, tasks=args.tasks, overrides=overrides,
                       backend=args.backend or "local", workers=args.workers or 2,
                       address=args.address, cache=args.cache,
                       progress=not (args.json or args.no_progress),
                       log=None if args.json else lambda m: print(m, file=sys.stderr))
    if args.json:
        print(json.dumps({"files": {k: str(v) for k, v in result.files.items()},
                          "gaps": result.gaps, "failed": result.failed,
                          "comparison": [c.__dict__ for c in result.comparison]}))
        return 1 if result.failed else 0
    print(result.files["comparison"].read_text())
    for line in result.failed:
        print(f"failed: {line}", file=sys.stderr)
    where = {"results": result.results, "report": result.files["report"],
             "plot": result.files["context_scaling_png"],
             "probe plot": result.files.get("probe_scaling_png"),
             "paper comparison": result.files["comparison"]}
    print("\n".join(f"{k + ':':<18}{v}" for k, v in where.items() if v is not None))
    return 1 if result.failed else 0

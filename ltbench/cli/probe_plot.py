"""``ltbench probe-plot``: plots of probe CSVs, accuracy against context length
and against the distance back to the evidence."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.evaluation.probe import read_probe_rows
from ltbench.reporting.probe_plots import group_rows, plot_probe


def register_probe_plot(subparsers: Any) -> None:
    """Add ``ltbench probe-plot``."""
    p = subparsers.add_parser("probe-plot", help="plot probe CSVs: accuracy vs context "
                                                 "length and vs disambiguation distance")
    p.add_argument("results", nargs="+", metavar="PROBE.csv")
    p.add_argument("--out", required=True, metavar="STEM", help="writes STEM.png and STEM.svg")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_probe_plot)


def cmd_probe_plot(args: argparse.Namespace) -> int:
    for path in args.results:
        if not Path(path).exists():
            raise ConfigError(f"no probe CSV at {path}")
    rows = [r for path in args.results for r in read_probe_rows(path)]
    png, svg = plot_probe(rows, args.out)
    groups = [{"task": g.task, "mode": g.mode, "policy": g.policy,
               "context_length": g.context_length, "decisions": g.accuracy.n,
               "accuracy": g.accuracy.mean, "accuracy_low": g.accuracy.low,
               "accuracy_high": g.accuracy.high} for g in group_rows(rows)]
    if args.json:
        print(json.dumps({"png": str(png), "svg": str(svg), "groups": groups}))
    else:
        for g in groups:
            print(f"{g['task']:<22} {g['mode']:<9} {g['policy']:<14} L={g['context_length']:<5}"
                  f" accuracy {g['accuracy']:.3f} [{g['accuracy_low']:.3f}, "
                  f"{g['accuracy_high']:.3f}] n={g['decisions']}")
        print(f"plots: {png}, {svg}")
    return 0

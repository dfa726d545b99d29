"""``ltbench report`` and ``ltbench tables``: the command line of
:mod:`ltbench.reporting` (tables and plots from results CSVs, and the
README's tables from ``results/``)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

from ltbench.cli.arguments import positive_int
from ltbench.core.presets import PRESETS
from ltbench.core.stats import DEFAULT_RESAMPLES
from ltbench.reporting.report import make_report
from ltbench.reporting.tables import draw_plots, render


def _confidence(text: str) -> float:
    """An argparse type: a confidence level in (0, 1)."""
    value = float(text)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"must be in (0, 1), got {value}")
    return value


def register_report(subparsers: Any) -> None:
    """Add ``ltbench report``."""
    p = subparsers.add_parser("report", help="tables and plots (with bootstrap intervals) "
                                             "from results CSVs")
    p.add_argument("results", nargs="+", metavar="RESULTS.csv", help="results CSVs")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="writes report.md, summary.csv and PNG/SVG plots here")
    p.add_argument("--preset", default=None, choices=sorted(PRESETS),
                   help="the preset the rows come from, where the CSV does not say")
    p.add_argument("--confidence", type=_confidence, default=0.95)
    p.add_argument("--resamples", type=positive_int, default=DEFAULT_RESAMPLES,
                   help=f"bootstrap resamples (default {DEFAULT_RESAMPLES})")
    p.add_argument("--seed", type=int, default=0, help="bootstrap seed")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON document")
    p.set_defaults(func=cmd_report)


def cmd_report(args: argparse.Namespace) -> int:
    report = make_report(args.results, args.out, preset=args.preset,
                         confidence=args.confidence, n_resamples=args.resamples, seed=args.seed)
    if args.json:
        print(json.dumps({
            "preset": report.preset, "notes": report.notes,
            "files": {k: str(v) for k, v in report.files.items()},
            "groups": [s.as_row() for s in report.summaries],
        }))
        return 0
    for s in report.summaries:
        k = s.key
        print(f"{k.task:<20} {k.mode:<9} {k.perturbation or '-':<10} {k.setting or '-':<24} "
              f"{k.policy:<14} L={k.context_length:<6} score {s.score.format(3)}  "
              f"success {s.successes}/{s.episodes}  (n={s.episodes}, seeds={s.train_seeds})")
    for note in report.notes:
        print(f"note: {note}")
    print(f"report: {report.files['report']}")
    return 0


def register_tables(subparsers: Any) -> None:
    """Add ``ltbench tables``."""
    p = subparsers.add_parser("tables", help="render the README's results tables from "
                                             "results/ (--check: say which differ)")
    p.add_argument("--readme", default="README.md")
    p.add_argument("--results", default="results")
    p.add_argument("--check", action="store_true",
                   help="exit 1 if a table differs from its data; write nothing")
    p.add_argument("--docs", default="docs", help="where the plots are redrawn")
    p.set_defaults(func=cmd_tables)


def cmd_tables(args: argparse.Namespace) -> int:
    readme = Path(args.readme)
    new, changed = render(readme.read_text(), Path(args.results))
    if args.check:
        for name in changed:
            print(f"README table {name!r} differs from what {args.results}/ renders",
                  file=sys.stderr)
        return 1 if changed else 0
    readme.write_text(new)
    print(f"rendered {', '.join(changed) or 'nothing new'}")
    for path in draw_plots(Path(args.results), Path(args.docs)):
        print(f"drew {path}")
    return 0

"""README tables rendered from the data in ``results/``.

A table in the README sits between two markers, ``<!-- table:NAME -->`` and
``<!-- /table -->``, and is whatever :data:`TABLES` renders for ``NAME``
from the committed files: ``ltbench tables`` rewrites them in place,
``ltbench tables --check`` exits 1 naming each table that differs (the
test suite runs the check, so the README cannot drift from its data).

- ``verify``: the experts at 5, 10 and 30 Hz, one CSV per cell in
  ``results/verify/`` named ``TASK[-MODE]-HZhz[-HOOK].csv``
  (``ltbench verify ... --csv``).
- ``demand``: the memory probe's decision distances at 5 Hz, one
  ``ltbench probe --policy expert --json`` document per task in
  ``results/memory_demand/``.
- ``pilot``: the small pilot's takeovers and probes (``results/small_pilot*/``,
  ``ltbench sweep sweeps/small_pilot*.toml``), with the memory gap.
- ``costs``: CPU minutes per cell, from each sweep folder's ``cells.jsonl``.
"""

from __future__ import annotations

import argparse
import csv
import json
import re
import sys
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ltbench.errors import ConfigError

RATES = (5, 10, 30)
MARKER = re.compile(r"(<!-- table:(?P<name>[\w-]+) -->\n)(?P<body>.*?)(<!-- /table -->)",
                    re.DOTALL)
VERIFY_NAME = re.compile(r"(?P<task>[A-Za-z]+-v\d+)(?:-(?P<mode>language|one_shot))?-"
                         r"(?P<hz>\d+)hz(?:-(?P<hook>\w+))?\.csv")


def _verify_cells(folder: Path) -> dict[tuple[str, str, str], dict[int, str]]:
    """``(task, mode, hook) -> {hz: "k/n"}`` (with ``, recovered r/f`` for a hook)."""
    cells: dict[tuple[str, str, str], dict[int, str]] = defaultdict(dict)
    for path in sorted(folder.glob("*.csv")):
        m = VERIFY_NAME.fullmatch(path.name)
        if m is None:
            continue
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        ok = sum(r["success"] == "1" for r in rows)
        text = f"{ok}/{len(rows)}"
        if m["hook"]:
            fired = [r for r in rows if r["fired"] not in ("", "[]")]
            recovered = sum(all(json.loads(r["recovered"] or "[]")) for r in fired)
            text = f"{text}, recovered {recovered}/{len(fired)}"
        cells[(m["task"], m["mode"] or "language", m["hook"] or "")][int(m["hz"])] = text
    return cells


def verify_table(root: Path) -> str:
    cells = _verify_cells(root / "verify")
    lines = ["| task | mode | perturbation | " + " | ".join(f"{hz} Hz" for hz in RATES) + " |",
             "|---|---|---|" + "---|" * len(RATES)]
    for (task, mode, hook), by_rate in sorted(cells.items()):
        lines.append(f"| {task} | {mode} | {hook or '-'} | "
                     + " | ".join(by_rate.get(hz, "not run") for hz in RATES) + " |")
    return "\n".join(lines) + "\n"


def _spread(values: Sequence[int | None]) -> str:
    known = sorted(v for v in values if v is not None)
    never = len(values) - len(known)
    if not known:
        return "never"
    mid = known[len(known) // 2]
    text = str(known[0]) if known[0] == known[-1] else f"{known[0]}-{known[-1]} (median {mid})"
    return text + (f", never {never}" if never else "")


def demand_table(root: Path) -> str:
    lines = ["| task | mode | episodes | decision (stage vs the alternative's) | decisions "
             "| distance, steps at 5 Hz |", "|---|---|---|---|---|---|"]
    for path in sorted((root / "memory_demand").glob("*.json")):
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ConfigError(f"{path} is not a probe document ({err})") from err
        task, mode, _ = path.stem.rsplit("-", 2)  # TASK-vN-MODE-5hz
        pairs: dict[str, list[int | None]] = defaultdict(list)
        for d in doc["by_decision"]:
            pairs[f"{d['stage']} vs {d['alt_stage']}"].append(d["distance"])
        for pair, values in sorted(pairs.items()):
            lines.append(f"| {task} | {mode} | {doc['episodes']} | {pair} | {len(values)} | "
                         f"{_spread(values)} |")
    return "\n".join(lines) + "\n"


def _pilot_rows(root: Path) -> dict[tuple[str, str], dict[str, list[dict[str, str]]]]:
    """``(task, mode) -> policy -> rows`` of the takeover rows under ``small_pilot*``."""
    from ltbench.results import read_rows

    out: dict[tuple[str, str], dict[str, list[dict[str, str]]]] = defaultdict(
        lambda: defaultdict(list))
    for path in sorted(root.glob("small_pilot*/results.csv")):
        for r in read_rows(path):
            if r["prefix"]:
                out[(r["task"].removeprefix("ltbench/"), r["mode"])][r["policy"]].append(r)
    return out


def _probe_accuracy(root: Path, task: str, policy: str) -> str:
    for path in sorted(root.glob(f"small_pilot*/probes/{policy}-{task}-L*.json")):
        doc = json.loads(path.read_text())
        if "accuracy" in doc and doc.get("decisions"):
            return (f"{doc['accuracy']:.3f} [{doc['accuracy_low']:.3f}, "
                    f"{doc['accuracy_high']:.3f}] ({doc['decisions']})")
        if "error" in doc:
            return "probe failed"
    return "-"


def _outcomes(rows: Sequence[dict[str, str]]) -> str:
    """The takeovers' outcomes as counts (``not recorded``: rows from before the
    ``takeover_outcome`` column)."""
    from envs.rubric import TAKEOVER_OUTCOMES

    counts = Counter(r["takeover_outcome"] for r in rows)
    parts = [f"{o.replace('_', ' ')} {counts.pop(o)}" for o in TAKEOVER_OUTCOMES if o in counts]
    if counts.get(""):
        parts.append(f"not recorded {counts.pop('')}")
    return ", ".join(parts + [f"{o} {n}" for o, n in sorted(counts.items())])


def pilot_table(root: Path) -> str:
    """Per task and policy: takeover-stage completion (Wilson 95%), mean
    score (bootstrap 95%), per stage, the probe; and the memory gap."""
    from ltbench.stats import bootstrap_interval, difference_interval, proportion_interval

    lines = ["| task | mode | policy | stage completed [95% CI] | mean score [95% CI] "
             "| by takeover stage | outcomes | probe accuracy [95% CI] (decisions) |",
             "|---|---|---|---|---|---|---|---|"]
    gaps = []
    for (task, mode), policies in sorted(_pilot_rows(root).items()):
        done: dict[str, list[float]] = {}
        for policy, rows in sorted(policies.items()):
            ok = [float(r["takeover_completed"] == "1") for r in rows]
            done[policy] = ok
            iv = proportion_interval(int(sum(ok)), len(ok))
            score = bootstrap_interval([float(r["score"]) for r in rows])
            stages: dict[str, list[float]] = defaultdict(list)
            for r, k in zip(rows, ok, strict=True):
                stages[r["takeover_stage"]].append(k)
            by_stage = ", ".join(f"{st} {int(sum(v))}/{len(v)}" for st, v in stages.items())
            lines.append(f"| {task} | {mode} | {policy} | {int(sum(ok))}/{len(ok)}, "
                         f"{iv.format(3)} | {score.format(3)} | {by_stage} | "
                         f"{_outcomes(rows)} | {_probe_accuracy(root, task, policy)} |")
        if "oracle_stage" in done and "single_step" in done:
            gap = difference_interval(done["oracle_stage"], done["single_step"])
            gaps.append(f"| {task} | {mode} | {gap.format(3)} |")
    lines += ["", "| task | mode | memory gap: oracle_stage minus single_step, stage "
              "completion [95% CI] |", "|---|---|---|", *gaps]
    return "\n".join(lines) + "\n"


def costs_table(root: Path) -> str:
    """CPU minutes per cell from the ``cells.jsonl`` under ``root``."""
    lines = ["| run | cell | demonstrations | training | probe | evaluation (seeds) "
             "| cell total (training + probe + evaluation) |", "|---|---|---|---|---|---|---|"]
    for path in sorted(root.glob("*/cells.jsonl")):
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if r.get("status") != "ok" or "eval_cpu_s" not in r:
                continue
            m = {k: float(r.get(f"{k}_cpu_s") or 0.0) / 60 for k in ("data", "train", "probe",
                                                                     "eval")}
            seeds = len(set(r.get("eval_seeds") or []))
            plays = len(r.get("eval_seeds") or [])
            cell = r["cell"].replace("|", " ")  # a cell id's separators would split the row
            lines.append(f"| {path.parent.name} | {cell} | {m['data']:.1f} | "
                         f"{m['train']:.1f} | {m['probe']:.1f} | {m['eval']:.1f} ({seeds} seeds,"
                         f" {plays} episodes) | {m['train'] + m['probe'] + m['eval']:.1f} |")
    return "\n".join(lines) + "\n"


TABLES: dict[str, Callable[[Path], str]] = {"verify": verify_table, "demand": demand_table,
                                            "pilot": pilot_table, "costs": costs_table}


def render(text: str, root: Path) -> tuple[str, list[str]]:
    """``text`` with every marked table rendered anew, and the names that changed."""
    changed: list[str] = []

    def one(m: re.Match[str]) -> str:
        name = m["name"]
        if name not in TABLES:
            raise ConfigError(f"unknown table {name!r}; known: {', '.join(TABLES)}")
        body = TABLES[name](root)
        if body != m["body"]:
            changed.append(name)
        return m.group(1) + body + m.group(4)

    return MARKER.sub(one, text), changed


def register_tables(subparsers: Any) -> None:
    """Add ``ltbench tables``."""
    p = subparsers.add_parser("tables", help="render the README's results tables from "
                                             "results/ (--check: say which differ)")
    p.add_argument("--readme", default="README.md")
    p.add_argument("--results", default="results")
    p.add_argument("--check", action="store_true",
                   help="exit 1 if a table differs from its data; write nothing")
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
    return 0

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
- ``costs``: CPU minutes per cell of the ``small`` runs, from their ``cells.jsonl``.
- ``small``, ``small_gaps``, ``small_paper``, ``small_stages`` and
  ``small_probe_pairs``: the context-scaling run on the
  assembly tasks (``results/small/``, :mod:`ltbench.reporting.small`).
- ``tiny_scaling`` and ``demo``: the tiny context-scaling run on Relay
  (``ltbench reproduce scaling --preset tiny --out results/tiny_scaling``)
  and the main job's (``ltbench demo --out results/demo``), per policy and
  context length: mean score, completions and the probe.

``ltbench tables`` also redraws the README's plots of those runs under
``docs/`` (``--check`` compares the tables only: a picture is not text).
"""

from __future__ import annotations

import csv
import json
import re
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.reporting import small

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


def _pilot_rows(root: Path, runs: str) -> dict[tuple[str, str], dict[str, list[dict[str, str]]]]:
    """``(task, mode) -> policy -> rows`` of the takeover rows under ``root/runs``."""
    from ltbench.core.results import read_rows

    out: dict[tuple[str, str], dict[str, list[dict[str, str]]]] = defaultdict(
        lambda: defaultdict(list))
    for path in sorted(root.glob(f"{runs}/results.csv")):
        for r in read_rows(path):
            if r["prefix"]:
                out[(r["task"].removeprefix("ltbench/"), r["mode"])][r["policy"]].append(r)
    return out


def _probe_accuracy(root: Path, runs: str, task: str, policy: str) -> str:
    """The probe of the latest run of ``policy`` (a sweep label) on ``task``,
    found through the runs' ``cells.jsonl``."""
    found = None
    for cells in sorted(root.glob(f"{runs}/cells.jsonl")):
        for line in cells.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if (r.get("policy") == policy and r.get("probe")
                    and str(r.get("task", "")).removeprefix("ltbench/") == task):
                found = cells.parent / r["probe"]
    if found is None or not found.exists():
        return "-"
    doc = json.loads(found.read_text())
    if "accuracy" in doc and doc.get("decisions"):
        return (f"{doc['accuracy']:.3f} [{doc['accuracy_low']:.3f}, "
                f"{doc['accuracy_high']:.3f}] ({doc['decisions']})")
    return "probe failed" if "error" in doc else "-"


def _outcomes(rows: Sequence[dict[str, str]]) -> str:
    """The takeovers' outcomes as counts (``not recorded``: rows from before the
    ``takeover_outcome`` column)."""
    from ltbench.core.types import TAKEOVER_OUTCOMES

    counts = Counter(r["takeover_outcome"] for r in rows)
    parts = [f"{o.replace('_', ' ')} {counts.pop(o)}" for o in TAKEOVER_OUTCOMES if o in counts]
    if counts.get(""):
        parts.append(f"not recorded {counts.pop('')}")
    return ", ".join(parts + [f"{o} {n}" for o, n in sorted(counts.items())])


def pilot_table(root: Path, runs: str = "small_pilot*") -> str:
    """Per task and policy of the runs ``root/runs``: takeover-stage completion
    (Wilson 95%), mean score (bootstrap 95%), per stage, the probe; and the
    memory gap where both the stage oracle and the single-step policy ran."""
    from ltbench.core.stats import bootstrap_interval, difference_interval, proportion_interval

    lines = ["| task | mode | policy | stage completed [95% CI] | mean score [95% CI] "
             "| by takeover stage | outcomes | probe accuracy [95% CI] (decisions) |",
             "|---|---|---|---|---|---|---|---|"]
    gaps = []
    for (task, mode), policies in sorted(_pilot_rows(root, runs).items()):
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
                         f"{_outcomes(rows)} | {_probe_accuracy(root, runs, task, policy)} |")
        if "oracle_stage" in done and "single_step" in done:
            gap = difference_interval(done["oracle_stage"], done["single_step"])
            gaps.append(f"| {task} | {mode} | {gap.format(3)} |")
    if gaps:
        lines += ["", "| task | mode | memory gap: oracle_stage minus single_step, stage "
                  "completion [95% CI] |", "|---|---|---|", *gaps]
    return "\n".join(lines) + "\n"


def costs_table(root: Path) -> str:
    """CPU minutes per cell of the ``small`` runs (``root/small*/cells.jsonl`` and
    ``root/small/*/cells.jsonl``; a cell run again is shown by its latest run,
    the one whose rows are kept), the cell's wall time, and each run's total."""
    lines = ["| run | cell | demonstrations | training | probe | evaluation (seeds) "
             "| cell total (training + probe + evaluation) | wall time |",
             "|---|---|---|---|---|---|---|---|"]
    for path in sorted([*root.glob("small*/cells.jsonl"), *root.glob("small/*/cells.jsonl")]):
        latest: dict[str, dict[str, Any]] = {}  # a rerun of a cell supersedes its earlier line
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if r.get("status") == "ok" and "eval_cpu_s" in r:
                latest.pop(r["cell"], None)
                latest[r["cell"]] = r
        run = path.parent.relative_to(root)
        total_cpu = total_wall = 0.0
        for r in latest.values():
            m = {k: float(r.get(f"{k}_cpu_s") or 0.0) / 60 for k in ("data", "train", "probe",
                                                                     "eval")}
            wall = sum(float(r.get(f"{k}_s") or 0.0) for k in ("train", "probe", "eval")) / 60
            cpu = m["train"] + m["probe"] + m["eval"]
            total_cpu, total_wall = total_cpu + cpu, total_wall + wall
            seeds = len(set(r.get("eval_seeds") or []))
            plays = len(r.get("eval_seeds") or [])
            cell = r["cell"].replace("|", " ")  # a cell id's separators would split the row
            lines.append(f"| {run} | {cell} | {m['data']:.1f} | "
                         f"{m['train']:.1f} | {m['probe']:.1f} | {m['eval']:.1f} ({seeds} seeds,"
                         f" {plays} episodes) | {cpu:.1f} | {wall:.1f} |")
        if latest:
            cells = f"{len(latest)} cell{'s' if len(latest) > 1 else ''}"
            lines.append(f"| {run} | **total, {cells}** (wall: the sum) | | | | | "
                         f"{total_cpu:.1f} ({total_cpu / 60:.2f} core-hours) | "
                         f"{total_wall:.1f} |")
    return "\n".join(lines) + "\n"


def _policy_order(folder: Path) -> list[str]:
    """The policies of the runs that wrote ``folder``, in their specs' order
    (``sweeps.jsonl``: an experiment's several sweeps, one after another)."""
    path = folder / "sweeps.jsonl"
    order: list[str] = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            policies = json.loads(line)["spec"]["policies"]
        except (json.JSONDecodeError, KeyError, TypeError):
            continue
        order += [p for p in policies if p not in order]
    return order


def scaling_table(folder: Path) -> str:
    """Per policy and context length of the run in ``folder``: mean score
    (bootstrap 95%), completions, and the probe's accuracy (Wilson 95%)."""
    from ltbench.reporting.probe_plots import probe_rows
    from ltbench.reporting.report import load_episodes, summarise

    if not (folder / "results.csv").is_file():
        raise ConfigError(f"{folder}/results.csv does not exist (run it first)")
    summaries = summarise(load_episodes([folder / "results.csv"])[0])
    probes = {(p.policy, p.context_length): p for p in probe_rows(folder)}
    order = _policy_order(folder)
    rank = {p: i for i, p in enumerate(order)}
    summaries.sort(key=lambda s: (rank.get(s.key.policy, len(rank)), s.key.policy,
                                  s.key.context_length))
    lines = ["| policy | context | mean score [95% CI] | completes | probe accuracy [95% CI] "
             "(decisions) |", "|---|---|---|---|---|"]
    for s in summaries:
        p = probes.get((s.key.policy, s.key.context_length))
        probe = "-" if p is None else (f"{p.accuracy:.3f} [{p.low:.3f}, {p.high:.3f}] "
                                       f"({p.decisions})")
        context = "-" if s.key.policy in ("expert", "random") else str(s.key.context_length)
        lines.append(f"| {s.key.policy} | {context} | {s.score.format(3)} | "
                     f"{s.successes}/{s.episodes} | {probe} |")
    return "\n".join(lines) + "\n"


#: The runs whose plots ``ltbench tables`` redraws: folder under results/ -> docs/ stem.
PLOTTED = {"tiny_scaling": "tiny", "demo": "demo"}


def draw_plots(root: Path, docs: Path) -> list[Path]:
    """Redraw ``docs/STEM_context_scaling.png`` and ``docs/STEM_probe_scaling.png``
    from each :data:`PLOTTED` run that is in ``root``."""
    from ltbench.reporting.probe_plots import plot_probes, probe_rows
    from ltbench.reporting.report import load_episodes, plot_context_scaling, save_figure, summarise

    written: list[Path] = []
    for name, stem in PLOTTED.items():
        folder = root / name
        if not (folder / "results.csv").is_file():
            continue
        fig = plot_context_scaling(summarise(load_episodes([folder / "results.csv"])[0]),
                                   preset="tiny")
        written.append(save_figure(fig, docs / f"{stem}_context_scaling")[0])
        probes = probe_rows(folder)
        if probes:
            written.append(plot_probes(probes, "tiny", docs / f"{stem}_probe_scaling")[0])
    for png in written:  # the README shows the PNGs; no SVG copies to keep in step
        png.with_suffix(".svg").unlink(missing_ok=True)
    return written + small.draw_plots(root, docs)


TABLES: dict[str, Callable[[Path], str]] = {
    "verify": verify_table, "demand": demand_table, "pilot": pilot_table, "costs": costs_table,
    "remedy": lambda root: pilot_table(root, "small_remedy*"),
    "tiny_scaling": lambda root: scaling_table(root / "tiny_scaling"),
    "demo": lambda root: scaling_table(root / "demo"),
    "small": small.takeover_table, "small_gaps": small.gap_table,
    "small_paper": small.paper_table, "small_stages": small.stage_table,
    "small_probe_pairs": small.probe_pair_table,
}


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

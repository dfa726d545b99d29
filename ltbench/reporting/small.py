"""The ``small`` context-scaling run on the assembly tasks, from ``results/small/``.

``results/small/`` holds one sweep folder per task and mode
(``results/small/PLAN.md`` lists them and the cells). From their rows this
module renders the README's tables and draws the run's plots:

- :func:`takeover_table`: per task, policy and context length, the
  takeover stages completed (Wilson 95%, pooled over training seeds, each
  seed's count beside it), the mean score (bootstrap 95% over training seeds,
  then takeovers), the takeovers' outcomes (wrong branch: the aliased decision
  taken wrong, the memory failure; motor failure: the right branch, not
  executed) and the memory probe's accuracy, pooled over the seeds' probes;
- :func:`gap_table`: per task, each policy's completion minus the
  single-step policy's, with its bootstrap interval: the stage oracle's is
  the memory gap, the memory policies' at their longest context what they
  recover of it;
- :func:`paper_table`: RoboTTT, GDN and single-step beside the paper's
  numbers;
- :func:`draw_plots`: one context-scaling figure (per task: completion and
  probe accuracy against context length, with chance, single-step, the
  oracle and the expert as lines) and one of probe accuracy against the
  distance back to the evidence.
"""

from __future__ import annotations

import json
from collections import Counter, defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ltbench.core.stats import (
    Interval,
    bootstrap_interval,
    difference_interval,
    proportion_interval,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

FOLDER = "small"
"""The run's folder under ``results/``."""
MEMORY_POLICIES = ("gdn", "robottt")
ORDER = ("expert", "random", "single_step", "single_step+registers", "history",
         "oracle_stage", "gdn", "robottt")
"""The tables' order of policies (others after, by name)."""
PAPER = {"robottt": 0.79, "gdn": 0.56, "single_step": 0.42}
"""The paper's average task progress over its tasks, per policy."""
PAPER_CONTEXT = ("8K", 0.715, "1K", 0.439)
"""The paper's RoboTTT at its longest and shortest context: 71.5% at 8K, 43.9% at 1K."""


@dataclass(frozen=True)
class Cell:
    """The takeover rows of one task, mode, policy and context length, all training seeds."""

    task: str
    mode: str
    policy: str
    context_length: int
    rows: tuple[dict[str, str], ...]

    @property
    def completed(self) -> list[float]:
        return [float(r["takeover_completed"] == "1") for r in self.rows]

    @property
    def seeds(self) -> list[str]:
        return [r["train_seed"] for r in self.rows]

    @property
    def completion(self) -> Interval:
        done = self.completed
        return proportion_interval(int(sum(done)), len(done))

    @property
    def score(self) -> Interval:
        return bootstrap_interval([float(r["score"]) for r in self.rows], groups=self.seeds)

    def per_seed(self) -> str:
        """Each training seed's completed takeovers, ``s0 9/60, s1 12/60``."""
        by: dict[str, list[float]] = defaultdict(list)
        for seed, done in zip(self.seeds, self.completed, strict=True):
            by[seed].append(done)
        return ", ".join(f"s{s or '-'} {int(sum(v))}/{len(v)}" for s, v in sorted(by.items()))


def _rank(policy: str) -> tuple[int, str]:
    return (ORDER.index(policy) if policy in ORDER else len(ORDER), policy)


def takeover_cells(root: Path) -> list[Cell]:
    """The takeover rows under ``root/small/*/results.csv``, as cells."""
    from ltbench.core.results import read_rows

    groups: dict[tuple[str, str, str, int], list[dict[str, str]]] = defaultdict(list)
    for path in sorted((root / FOLDER).glob("*/results.csv")):
        for r in read_rows(path):
            if r["prefix"]:
                key = (r["task"].removeprefix("ltbench/"), r["mode"], r["policy"],
                       int(r["context_length"]))
                groups[key].append(r)
    cells = [Cell(*key, tuple(rows)) for key, rows in groups.items()]
    return sorted(cells, key=lambda c: (c.task, c.mode, _rank(c.policy), c.context_length))


def probe_records(root: Path) -> dict[tuple[str, str, str, int], list[dict[str, Any]]]:
    """``(task, mode, policy, context) -> [decision, ...]``: every probed
    decision of the run (the probe files' ``by_decision`` entries), pooled
    over training seeds (each checkpoint's probe once, found through the
    folders' ``cells.jsonl``)."""
    out: dict[tuple[str, str, str, int], list[dict[str, Any]]] = defaultdict(list)
    for cells in sorted((root / FOLDER).glob("*/cells.jsonl")):
        seen: set[str] = set()
        for line in cells.read_text().splitlines():
            r = json.loads(line)
            name = r.get("probe")
            file = cells.parent / str(name or "")
            if not name or name in seen or not file.is_file():
                continue
            seen.add(name)
            doc = json.loads(file.read_text())
            if "by_decision" not in doc:  # a probe that failed
                continue
            key = (str(r["task"]).removeprefix("ltbench/"), str(doc["mode"]), str(r["policy"]),
                   int(r["context_length"]))
            out[key] += doc["by_decision"]
    return out


def probe_decisions(root: Path) -> dict[tuple[str, str, str, int], list[tuple[int | None, bool]]]:
    """``(task, mode, policy, context) -> [(distance, correct), ...]`` of
    :func:`probe_records`."""
    return {key: [(d.get("distance"), bool(d["correct"])) for d in decisions]
            for key, decisions in probe_records(root).items()}


def _accuracy(decisions: Sequence[tuple[int | None, bool]]) -> Interval:
    return proportion_interval(sum(c for _, c in decisions), len(decisions))


def _outcomes(rows: Sequence[dict[str, str]]) -> str:
    from ltbench.core.types import TAKEOVER_OUTCOMES

    counts = Counter(r["takeover_outcome"] for r in rows)
    return ", ".join(f"{o.replace('_', ' ')} {counts[o]}" for o in TAKEOVER_OUTCOMES
                     if counts[o])


def _context(cell: Cell) -> str:
    return "-" if cell.policy in ("expert", "random") else str(cell.context_length)


def takeover_table(root: Path) -> str:
    """Per task, mode, policy and context length: completion, score, outcomes, probe."""
    probes = probe_decisions(root)
    lines = ["| task | mode | policy | context | takeover stages completed [95% CI] "
             "(per training seed) | mean score [95% CI] | outcomes | probe accuracy "
             "[95% CI] (decisions) |", "|---|---|---|---|---|---|---|---|"]
    for c in takeover_cells(root):
        decisions = probes.get((c.task, c.mode, c.policy, c.context_length), [])
        probe = (f"{_accuracy(decisions).format(3)} ({len(decisions)})" if decisions else "-")
        done = c.completed
        lines.append(f"| {c.task} | {c.mode} | {c.policy} | {_context(c)} | "
                     f"{int(sum(done))}/{len(done)}, {c.completion.format(3)} ({c.per_seed()}) "
                     f"| {c.score.format(3)} | {_outcomes(c.rows)} | {probe} |")
    if len(lines) == 2:
        lines.append("| (no cell has finished yet) | | | | | | | |")
    return "\n".join(lines) + "\n"


def stage_table(root: Path) -> str:
    """Per task, one row per policy and context, one column per takeover
    stage: completed / wrong branch / other failures (motor failure, broken
    rule) of that stage's takeovers. A stage that no learned policy
    completes is a floor of the measurement, whatever the memory."""
    by_task: dict[str, list[Cell]] = defaultdict(list)
    for c in takeover_cells(root):
        by_task[c.task].append(c)
    blocks = []
    for task, cells in by_task.items():
        stages = sorted({r["takeover_stage"] for c in cells for r in c.rows},
                        key=lambda s: min(int(r["takeover_step"] or 0) for c in cells
                                          for r in c.rows if r["takeover_stage"] == s))
        lines = [f"| {task}: policy | context | " + " | ".join(f"`{s}`" for s in stages) + " |",
                 "|---|---|" + "---|" * len(stages)]
        for c in cells:
            counts = {s: Counter(r["takeover_outcome"] for r in c.rows
                                 if r["takeover_stage"] == s) for s in stages}
            lines.append(f"| {c.policy} | {_context(c)} | " + " | ".join(
                f"{n['completed']} / {n['wrong_branch']} / "
                f"{sum(n.values()) - n['completed'] - n['wrong_branch']}"
                for n in counts.values()) + " |")
        blocks.append("\n".join(lines))
    if not blocks:
        return "(no cell has finished yet)\n"
    return "\n\n".join(blocks) + "\n"


def _pair_label(stage: str, alt_stage: str) -> str:
    """A probe decision's column: the stage and the look-alike stage, or the
    same stage under another target (Circuit's one-shot pairs)."""
    if stage == alt_stage:
        return f"`{stage}`, another target"
    return f"`{stage}` not `{alt_stage}`"


def probe_pair_table(root: Path) -> str:
    """Per task, one row per probed policy and context, one column per
    decision (the stage the expert is in, and the look-alike stage it could
    be mistaken for): correct / probed decisions. The pooled accuracy of
    :func:`takeover_table` weighs the decisions by how often they occur."""
    records = probe_records(root)
    by_task: dict[str, list[tuple[str, str, list[dict[str, Any]]]]] = defaultdict(list)
    for (task, _mode, policy, context), decisions in sorted(
            records.items(), key=lambda kv: (kv[0][0], _rank(kv[0][2]), kv[0][3])):
        shown = "-" if policy in ("expert", "random") else str(context)
        by_task[task].append((policy, shown, decisions))
    blocks = []
    for task, rows in by_task.items():
        pairs = sorted({(d["stage"], d["alt_stage"]) for _, _, ds in rows for d in ds})
        lines = [f"| {task}: policy | context | "
                 + " | ".join(_pair_label(a, b) for a, b in pairs) + " |",
                 "|---|---|" + "---|" * len(pairs)]
        for policy, shown_context, decisions in rows:
            cells = []
            for pair in pairs:
                mine = [d for d in decisions if (d["stage"], d["alt_stage"]) == pair]
                cells.append(f"{sum(bool(d['correct']) for d in mine)}/{len(mine)}")
            lines.append(f"| {policy} | {shown_context} | " + " | ".join(cells) + " |")
        blocks.append("\n".join(lines))
    if not blocks:
        return "(no probe has finished yet)\n"
    return "\n\n".join(blocks) + "\n"


def _longest(cells: Sequence[Cell], policy: str) -> Cell | None:
    mine = [c for c in cells if c.policy == policy]
    return max(mine, key=lambda c: c.context_length) if mine else None


def gap_table(root: Path) -> str:
    """Per task and mode: the stage oracle's and the memory policies' (at their
    longest context) completion minus the single-step policy's."""
    by_task: dict[tuple[str, str], list[Cell]] = defaultdict(list)
    for c in takeover_cells(root):
        by_task[(c.task, c.mode)].append(c)
    lines = ["| task | mode | policy | context | completion minus single_step's [95% CI] |",
             "|---|---|---|---|---|"]
    for (task, mode), cells in sorted(by_task.items()):
        base = _longest(cells, "single_step")
        for policy in ("oracle_stage", *MEMORY_POLICIES):
            cell = _longest(cells, policy)
            if base is None or cell is None:
                continue
            gap = difference_interval(cell.completed, base.completed, cell.seeds, base.seeds)
            label = "memory gap: oracle_stage" if policy == "oracle_stage" else policy
            lines.append(f"| {task} | {mode} | {label} | {_context(cell)} | {gap.format(3)} |")
    if len(lines) == 2:
        lines.append("| (single_step and another policy have not both finished) | | | | |")
    return "\n".join(lines) + "\n"


def paper_table(root: Path) -> str:
    """RoboTTT, GDN and single-step beside the paper: the mean over tasks of
    each one's completion (memory policies at their longest context), and
    RoboTTT's longest context against its shortest."""
    cells = takeover_cells(root)
    tasks = sorted({(c.task, c.mode) for c in cells})
    lines = ["| policy | tasks measured | mean takeover completion here | paper (average "
             "task progress) |", "|---|---|---|---|"]
    for policy, paper in PAPER.items():
        rates = [c.completion.mean for t in tasks
                 if (c := _longest([x for x in cells if (x.task, x.mode) == t], policy))]
        here = f"{sum(rates) / len(rates):.3f}" if rates else "not run"
        lines.append(f"| {policy} | {len(rates)} of {len(tasks)} | {here} | {paper:.2f} |")
    long_label, long_paper, short_label, short_paper = PAPER_CONTEXT
    lines += ["", "| task | mode | RoboTTT, longest context | RoboTTT, shortest context | "
              f"paper: {long_label} vs {short_label} |", "|---|---|---|---|---|"]
    for task, mode in tasks:
        mine = sorted((c for c in cells if (c.task, c.mode) == (task, mode)
                       and c.policy == "robottt"), key=lambda c: c.context_length)
        if len(mine) < 2:
            continue
        lo, hi = mine[0], mine[-1]
        lines.append(f"| {task} | {mode} | L{hi.context_length} {hi.completion.format(3)} | "
                     f"L{lo.context_length} {lo.completion.format(3)} | "
                     f"{long_paper:.3f} vs {short_paper:.3f} |")
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------- plots
def _panel(ax: Any, points: dict[str, list[tuple[int, Interval]]], ylabel: str,
           chance: float | None = None) -> None:
    """Curves for the memory policies, lines (with bands) for the others."""
    from ltbench.reporting.report import (
        REFERENCE_LINES,
        context_axis,
        curve_color,
        error_bars,
        reference_line,
    )

    if chance is not None:
        ax.axhline(chance, color="black", linestyle=":", linewidth=1.0,
                   label=f"chance ({chance:g})")
    ticks: set[int] = set()
    curves = 0
    for policy in sorted(points, key=_rank):
        pts = sorted(points[policy])
        if policy not in MEMORY_POLICIES and policy in REFERENCE_LINES and len(pts) == 1:
            reference_line(ax, policy, pts[0][1], f" ({pts[0][1].mean:.2f})")
            continue
        ticks |= {x for x, _ in pts}
        ivs = [iv for _, iv in pts]
        ax.errorbar([x for x, _ in pts], [iv.mean for iv in ivs], yerr=error_bars(ivs),
                    marker="o", capsize=3, label=policy, color=curve_color(curves))
        curves += 1
    context_axis(ax, sorted(ticks) or [1])
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize="small", loc="upper left", bbox_to_anchor=(1.01, 1.0))


def scaling_figure(root: Path) -> Figure:
    """Per task and mode, completion and probe accuracy against context length."""
    from matplotlib.figure import Figure

    from ltbench.evaluation.probe import CHANCE

    cells = takeover_cells(root)
    probes = probe_decisions(root)
    conditions = sorted({(c.task, c.mode) for c in cells} | {k[:2] for k in probes})
    fig = Figure(figsize=(13.0, 3.8 * max(1, len(conditions)) + 0.6), layout="constrained")
    axes = fig.subplots(max(1, len(conditions)), 2, squeeze=False)
    for (left, right), (task, mode) in zip(axes, conditions, strict=False):
        done: dict[str, list[tuple[int, Interval]]] = defaultdict(list)
        for c in cells:
            if (c.task, c.mode) == (task, mode):
                done[c.policy].append((c.context_length, c.completion))
        probed: dict[str, list[tuple[int, Interval]]] = defaultdict(list)
        for (t, m, policy, context), decisions in probes.items():
            if (t, m) == (task, mode):
                probed[policy].append((context, _accuracy(decisions)))
        _panel(left, done, "takeover stages completed (95% Wilson)")
        _panel(right, probed, "aliased-decision accuracy (95% Wilson)", chance=CHANCE)
        left.set_title(f"{task} · {mode}: closed loop (expert-prefix takeovers)",
                       fontsize="medium")
        right.set_title(f"{task} · {mode}: memory probe (teacher forcing)", fontsize="medium")
    fig.suptitle("Context scaling on the assembly tasks (preset small: 5 Hz, the tiny model, "
                 "one training seed unless the table says more)")
    return fig


def distance_figure(root: Path) -> Figure:
    """Probe accuracy against the distance back to the evidence, one panel per
    task and mode, for every probed policy and context but the expert."""
    from matplotlib.figure import Figure

    from ltbench.reporting.probe_plots import ProbeGroup, distance_panel

    conditions: dict[tuple[str, str], dict[str, list[ProbeGroup]]] = defaultdict(
        lambda: defaultdict(list))
    for (task, mode, policy, context), decisions in sorted(probe_decisions(root).items()):
        conditions[(task, mode)][policy].append(
            ProbeGroup(task, mode, policy, context, tuple(decisions)))
    fig = Figure(figsize=(7.5 * max(1, len(conditions)), 4.2), layout="constrained")
    axes = fig.subplots(1, max(1, len(conditions)), squeeze=False)[0]
    for ax, ((task, mode), policies) in zip(axes, sorted(conditions.items()), strict=False):
        distance_panel(ax, policies)
        ax.set_title(f"{task} · {mode}", fontsize="medium")
    fig.suptitle("Memory probe against memory demand (preset small)")
    return fig


def draw_plots(root: Path, docs: Path) -> list[Path]:
    """``docs/small_context_scaling.png`` and ``docs/small_probe_distance.png``,
    once the run has rows."""
    from ltbench.reporting.report import save_figure

    if not list((root / FOLDER).glob("*/results.csv")):
        return []
    docs.mkdir(parents=True, exist_ok=True)
    written = [save_figure(scaling_figure(root), docs / "small_context_scaling")[0]]
    if probe_decisions(root):
        written.append(save_figure(distance_figure(root), docs / "small_probe_distance")[0])
    for png in written:  # the README shows the PNGs
        png.with_suffix(".svg").unlink(missing_ok=True)
    return written

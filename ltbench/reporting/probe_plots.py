"""The memory probe's results as plots and tables: accuracy against context
length and against the distance back to the evidence (from probe CSVs), and
an experiment folder's probe documents as rows, a table and a plot, with
chance and the references as lines."""

from __future__ import annotations

import json
import math
import os
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ltbench.core.errors import ConfigError
from ltbench.core.stats import Interval, proportion_interval
from ltbench.evaluation.probe import CHANCE, distance_bin
from ltbench.reporting.report import context_axis, error_bars, is_reference, reference_line

if TYPE_CHECKING:
    from matplotlib.figure import Figure


@dataclass(frozen=True)
class ProbeGroup:
    """The teacher-forced rows of one (task, mode, policy, context length)."""

    task: str
    mode: str
    policy: str
    context_length: int
    outcomes: tuple[tuple[int | None, bool], ...]
    """``(distance, correct)`` of each decision."""

    @property
    def accuracy(self) -> Interval:
        return proportion_interval(sum(c for _, c in self.outcomes), len(self.outcomes))

    def by_distance(self, exact: bool = False) -> list[tuple[int, str, Interval]]:
        """``(order, label, accuracy)`` per distance bin (:func:`distance_bin`),
        or per distance with ``exact``."""
        bins: dict[tuple[int, str], list[bool]] = defaultdict(list)
        for distance, correct in self.outcomes:
            key = (distance, str(distance)) if exact and distance is not None \
                else distance_bin(distance)
            bins[key].append(correct)
        return [(order, label, proportion_interval(sum(v), len(v)))
                for (order, label), v in sorted(bins.items())]


def group_rows(rows: Iterable[Mapping[str, Any]]) -> list[ProbeGroup]:
    """The teacher-forced rows per task, mode, policy and context length,
    pooled over training seeds and checkpoints."""
    cells: dict[tuple[str, str, str, int], list[tuple[int | None, bool]]] = defaultdict(list)
    for r in rows:
        if str(r.get("probe")) != "teacher_forced":
            continue
        text = str(r.get("distance") or "")
        correct = str(r.get("correct")) in ("1", "True", "true")
        cells[(str(r["task"]), str(r["mode"]), str(r["policy"]), int(r["context_length"]))
              ].append((int(text) if text else None, correct))
    return [ProbeGroup(task, mode, policy, context, tuple(items))
            for (task, mode, policy, context), items in sorted(cells.items())]


EXACT_DISTANCES = 12
"""The distance view shows each distance when a panel has at most this many
distinct ones, else power-of-two bins."""


def _scaling_panel(ax: Any, policies: Mapping[str, list[ProbeGroup]]) -> None:
    ax.axhline(CHANCE, color="black", linestyle=":", linewidth=1.0, label="chance (0.5)")
    if "expert" not in policies:
        ax.axhline(1.0, color="dimgray", linestyle="-", linewidth=1.2,
                   label="expert (1.0 by construction)")
    ticks: set[int] = set()
    for policy, groups in sorted(policies.items()):
        groups = sorted(groups, key=lambda g: g.context_length)
        if is_reference(policy, {g.context_length for g in groups}):
            acc = groups[0].accuracy
            reference_line(ax, policy, acc, f" ({acc.mean:.2f})")
            continue
        ivs = [g.accuracy for g in groups]
        ticks |= {g.context_length for g in groups}
        ax.errorbar([g.context_length for g in groups], [i.mean for i in ivs],
                    yerr=error_bars(ivs), marker="o", capsize=3, label=policy)
    context_axis(ax, sorted(ticks) or [1])
    ax.set_ylabel("aliased-decision accuracy (95% Wilson)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize="small")


def distance_panel(ax: Any, policies: Mapping[str, list[ProbeGroup]]) -> None:
    shown = [g for p, groups in sorted(policies.items()) if p != "expert"  # expert: the line
             for g in sorted(groups, key=lambda g: g.context_length)]
    exact = len({d for g in shown for d, _ in g.outcomes}) <= EXACT_DISTANCES
    labels = {order: label for g in shown for order, label, _ in g.by_distance(exact)}
    position = {order: i for i, order in enumerate(sorted(labels))}
    ax.axhline(CHANCE, color="black", linestyle=":", linewidth=1.0, label="chance (0.5)")
    ax.axhline(1.0, color="dimgray", linestyle="-", linewidth=1.0, label="expert")
    for i, g in enumerate(shown):
        dodge = 0.3 * ((i + 0.5) / len(shown) - 0.5)  # side by side within a bin
        binned = g.by_distance(exact)
        ivs = [iv for _, _, iv in binned]
        ax.errorbar([position[o] + dodge for o, _, _ in binned], [iv.mean for iv in ivs],
                    yerr=error_bars(ivs), marker="o", capsize=3,
                    label=f"{g.policy} (L={g.context_length})")
    ax.set_xticks(range(len(position)), labels=[labels[o] for o in sorted(labels)])
    ax.set_xlabel("distance back to the evidence (timesteps"
                  + ("" if exact else ", power-of-two bins") + ")")
    ax.set_ylabel("accuracy (95% Wilson)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend(fontsize="small")


def probe_figure(rows: Iterable[Mapping[str, Any]]) -> Figure:
    """One row of two panels per task and mode: accuracy against context
    length (sequence policies as curves, reference policies, chance and the
    expert as lines), and accuracy per distance bin."""
    from matplotlib.figure import Figure

    conditions: dict[tuple[str, str], dict[str, list[ProbeGroup]]] = defaultdict(
        lambda: defaultdict(list))
    for g in group_rows(rows):
        conditions[(g.task, g.mode)][g.policy].append(g)
    if not conditions:
        raise ConfigError("no teacher-forced probe rows to plot")
    fig = Figure(figsize=(12.0, 4.2 * len(conditions) + 0.6), layout="constrained")
    axes = fig.subplots(len(conditions), 2, squeeze=False)
    for (left, right), ((task, mode), policies) in zip(axes, sorted(conditions.items()),
                                                       strict=True):
        _scaling_panel(left, policies)
        distance_panel(right, policies)
        left.set_title(f"{task} · {mode}: accuracy vs context length", fontsize="medium")
        right.set_title(f"{task} · {mode}: by disambiguation distance", fontsize="medium")
    fig.suptitle("Memory probe: aliased-decision accuracy (teacher forcing)")
    return fig


def plot_probe(rows: Iterable[Mapping[str, Any]], out: str | os.PathLike[str]
               ) -> tuple[Path, Path]:
    """Write ``out.png`` and ``out.svg`` (:func:`probe_figure`); returns both paths."""
    from ltbench.reporting.report import save_figure

    stem = Path(out)
    if stem.suffix.lower() in (".png", ".svg"):
        stem = stem.with_suffix("")
    stem.parent.mkdir(parents=True, exist_ok=True)
    return save_figure(probe_figure(rows), stem)


def _task_name(task: str) -> str:
    return task.removeprefix("ltbench/")


# ------------------------------------------------------------ the probes
@dataclass(frozen=True)
class ProbeRow:
    """One checkpoint's memory probe: aliased-decision accuracy with its interval."""

    policy: str
    task: str
    context_length: int
    train_seed: str
    accuracy: float
    low: float
    high: float
    decisions: int
    chance: float


def probe_rows(out: Path) -> list[ProbeRow]:
    """The probes of ``out`` (``probes/*.json``), labelled by the cells that ran them."""
    path = out / "cells.jsonl"
    if not path.exists():
        return []
    seen: dict[str, ProbeRow] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        file = out / str(r.get("probe") or "")
        if not r.get("probe") or r["probe"] in seen or not file.is_file():
            continue
        doc = json.loads(file.read_text())
        if "accuracy" not in doc:
            continue
        seen[r["probe"]] = ProbeRow(
            r["policy"], _task_name(r["task"]), int(r["context_length"]), str(r["train_seed"]),
            float(doc["accuracy"]), float(doc.get("accuracy_low", math.nan)),
            float(doc.get("accuracy_high", math.nan)), int(doc.get("decisions", 0)),
            float(doc.get("chance", 0.5)))
    return sorted(seen.values(), key=lambda p: (p.task, p.policy, p.context_length))


def render_probes(rows: Sequence[ProbeRow]) -> str:
    lines = ["## Memory probe: aliased-decision accuracy (teacher-forced)", "",
             "| task | policy | context | train seed | accuracy [95% CI] | decisions | chance |",
             "|---|---|---|---|---|---|---|"]
    lines += [f"| {p.task} | {p.policy} | {p.context_length} | {p.train_seed} | "
              f"{p.accuracy:.3f} [{p.low:.3f}, {p.high:.3f}] | {p.decisions} | {p.chance:g} |"
              for p in rows]
    return "\n".join(lines) + "\n"


def plot_probes(rows: Sequence[ProbeRow], preset_name: str, stem: Path) -> tuple[Path, Path]:
    """Probe accuracy against context length per policy and task, chance dotted."""
    from matplotlib.figure import Figure

    from ltbench.core.policy import FIXED_CONTEXT
    from ltbench.reporting.report import REFERENCE_LINES, curve_color, preset_label, save_figure

    tasks = sorted({p.task for p in rows})
    fig = Figure(figsize=(7.0 * len(tasks), 3.8), layout="constrained")
    for ax, task in zip(fig.subplots(1, len(tasks), squeeze=False)[0], tasks, strict=True):
        mine = [p for p in rows if p.task == task]
        curves = 0
        for policy in sorted({p.policy for p in mine}):
            pts = sorted((p for p in mine if p.policy == policy), key=lambda p: p.context_length)
            if policy in FIXED_CONTEXT:  # one context length: a reference line
                _, color, style = REFERENCE_LINES.get(policy, (policy, "black", "--"))
                ax.axhline(pts[0].accuracy, color=color, linestyle=style, linewidth=1.2,
                           label=f"{policy} (L={pts[0].context_length})")
                continue
            ax.errorbar([p.context_length for p in pts], [p.accuracy for p in pts],
                        yerr=[[max(0.0, p.accuracy - p.low) for p in pts],
                              [max(0.0, p.high - p.accuracy) for p in pts]],
                        marker="o", capsize=3, label=policy, color=curve_color(curves))
            curves += 1
        ax.axhline(mine[0].chance, color="tab:gray", linestyle=":", label="chance")
        ticks = sorted({p.context_length for p in mine if p.policy not in FIXED_CONTEXT})
        ax.set_xscale("log", base=2)
        if ticks:
            ax.set_xticks(ticks, labels=[str(t) for t in ticks])
            ax.minorticks_off()
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("context length (timesteps, log2 axis)")
        ax.set_ylabel("aliased-decision accuracy (95% CI)")
        ax.set_title(task, fontsize="medium")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle(f"Memory probe{preset_label(preset_name)}")
    return save_figure(fig, stem)

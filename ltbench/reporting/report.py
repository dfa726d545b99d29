"""``ltbench report``: tables and plots from results CSVs (DESIGN 7).

Reads one or more results CSVs (one row per episode, :mod:`ltbench.core.results`),
groups the episodes by task, configuration split, mode, perturbation,
setting (control rate, observation mode, preset and training steps:
:data:`ltbench.core.results.SETTING_COLUMNS`), policy and context length (an
expert-prefix episode's mode reads ``<mode>+prefix@<takeover stage>``, so it
is never pooled with full episodes), and for each group gives

- the mean score with a 95% percentile bootstrap interval, resampling
  training seeds and then episodes (:func:`ltbench.core.stats.bootstrap_interval`);
- full successes as k/n, with a Wilson interval;
- recoveries: of the episodes where a perturbation fired (the ``fired``
  column lists the hooks that fired, ``recovered`` whether each was
  recovered from), those that recovered from every one, as k/n;
- the episode and training-seed counts.

It writes ``report.md`` (a markdown table and notes), ``summary.csv`` (one
row per group) and two plots, each as PNG and SVG:

- ``context_scaling``: score against context length (log2 axis), one panel
  per task (and split, mode, perturbation), one curve per sequence policy,
  with the reference policies (random: chance, single_step: memoryless,
  expert, oracle_stage, history) drawn as horizontal lines with their
  interval as a band;
- ``task_bars``: the score of each policy on each task, sequence policies at
  the longest context length they were evaluated at.

Rows that differ in any of those are never pooled; exact duplicates (the
same episode key, :data:`ltbench.core.results.KEY_COLUMNS`) count once, and the
console says how many were dropped. A file written before the setting
columns still reads: its setting shows as unknown (``?``).

When the rows come from the ``tiny`` preset (the ``preset`` column, or the
``--preset`` flag where the CSV has none, as files before it do not) every
plot title says "smoke test (tiny preset)". Plots are drawn on
:class:`matplotlib.figure.Figure` directly (the Agg canvas; no pyplot and
no global backend switch); SVG text stays text, so titles can be searched.
"""

from __future__ import annotations

import csv
import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

from ltbench.core.errors import LtbenchError
from ltbench.core.results import (
    ADDED_COLUMNS,
    COLUMNS,
    SETTING_COLUMNS,
    UNKNOWN,
    read_rows,
    row_key,
)
from ltbench.core.stats import DEFAULT_RESAMPLES, Interval, bootstrap_interval, proportion_interval

if TYPE_CHECKING:
    from matplotlib.figure import Figure

REFERENCE_LINES: dict[str, tuple[str, str, str]] = {
    "random": ("chance (random)", "tab:gray", ":"),
    "single_step": ("memoryless (single_step)", "tab:red", "--"),
    "expert": ("expert", "dimgray", "-"),
    "oracle_stage": ("oracle (oracle_stage)", "tab:green", "-."),
    "oracle": ("oracle", "tab:green", "-."),
    "history": ("history", "tab:purple", "--"),
}
"""Policies with one context length, drawn as reference lines in every plot
(results, probes, reproductions): their label, colour and line style."""

CURVE_COLORS = ("tab:blue", "tab:orange", "tab:brown", "tab:pink", "tab:olive", "tab:cyan",
                "black", "gold")
"""Colours of the curves, none of the reference lines' (which keep theirs)."""


def curve_color(i: int) -> str:
    return CURVE_COLORS[i % len(CURVE_COLORS)]


SUMMARY_COLUMNS = (
    "task", "split", "mode", "perturbation", "setting", "policy", "context_length", "episodes",
    "train_seeds", "score_mean", "score_low", "score_high", "successes", "success_rate",
    "success_low", "success_high", "fired", "recovered", "recovery_rate", "recovery_low",
    "recovery_high",
)
PLOTS = ("context_scaling", "task_bars")
MIN_OFFICIAL_SEEDS = 3
"""DESIGN 7: official numbers use at least 3 training seeds."""


class ResultsError(LtbenchError, ValueError):
    """A results CSV that is missing, empty or malformed."""


class GroupKey(NamedTuple):
    task: str
    split: str
    mode: str
    perturbation: str
    policy: str
    context_length: int
    setting: str = ""
    """The control rate, observation mode, preset and training steps
    (:func:`setting_label`): rows that differ in one are never pooled."""

    @property
    def condition(self) -> tuple[str, str, str, str, str]:
        """What a plot panel holds: everything but the policy and context length."""
        return self.task, self.split, self.mode, self.perturbation, self.setting


def setting_label(row: Mapping[str, str]) -> str:
    """A row's :data:`ltbench.core.results.SETTING_COLUMNS` as one label, e.g.
    ``5 Hz · state · preset small · 1500 steps`` (``?`` marks a field a file
    written before those columns lacks; an empty one does not apply, as the
    training steps of a policy that is not trained)."""
    values = [row.get(c, "") for c in SETTING_COLUMNS]
    if all(v == UNKNOWN for v in values):
        return "setting unknown"
    hz, obs_mode, preset, steps = values
    parts = [f"{hz} Hz" if hz else "", obs_mode, f"preset {preset}" if preset else "",
             f"{steps} steps" if steps else ""]
    return " · ".join(p for p in parts if p)


@dataclass(frozen=True)
class Episode:
    """The fields of one results row that the report uses."""

    key: GroupKey
    train_seed: str
    score: float
    success: bool
    fired: bool
    recovered: bool
    preset: str = ""


@dataclass(frozen=True)
class GroupSummary:
    key: GroupKey
    train_seeds: int
    score: Interval
    successes: int
    success: Interval
    fired: int
    recovered: int
    recovery: Interval | None

    @property
    def episodes(self) -> int:
        return self.score.n

    def as_row(self) -> dict[str, Any]:
        """The ``summary.csv`` row (and the ``--json`` group object)."""
        rec = self.recovery
        return {
            **self.key._asdict(), "episodes": self.episodes, "train_seeds": self.train_seeds,
            "score_mean": self.score.mean, "score_low": self.score.low,
            "score_high": self.score.high, "successes": self.successes,
            "success_rate": self.success.mean, "success_low": self.success.low,
            "success_high": self.success.high, "fired": self.fired, "recovered": self.recovered,
            "recovery_rate": None if rec is None else rec.mean,
            "recovery_low": None if rec is None else rec.low,
            "recovery_high": None if rec is None else rec.high,
        }


@dataclass(frozen=True)
class Report:
    summaries: list[GroupSummary]
    preset: str | None
    files: dict[str, Path]
    notes: list[str]
    figures: dict[str, Figure]


# ------------------------------------------------------------------ reading
def _read_file(path: Path) -> list[dict[str, str]]:
    if not path.exists():
        raise ResultsError(f"results file {path} does not exist")
    if not path.is_file():
        raise ResultsError(f"results file {path} is not a file")
    with path.open(newline="") as f:
        header = next(csv.reader(f), None)
    if not header:
        raise ResultsError(f"results file {path} is empty (no header, no rows)")
    missing = [c for c in COLUMNS if c not in header and c not in ADDED_COLUMNS]
    unexpected = [c for c in header if c not in COLUMNS]
    if missing or unexpected:
        raise ResultsError(f"{path} is not an ltbench results CSV: missing columns {missing}, "
                           f"unexpected columns {unexpected}")
    rows = read_rows(path)
    unknown = [c for c in SETTING_COLUMNS if c not in header]
    return [{**r, **dict.fromkeys(unknown, UNKNOWN)} for r in rows] if unknown else rows


def _json_list(text: str, what: str, where: str) -> list[Any]:
    try:
        value = json.loads(text) if text else []
    except json.JSONDecodeError as err:
        raise ResultsError(f"{where}: {what} {text!r} is not a JSON list") from err
    if not isinstance(value, list):
        raise ResultsError(f"{where}: {what} {text!r} is not a JSON list")
    return value


def _parse(row: Mapping[str, str], where: str) -> Episode:
    try:
        score = float(row["score"])
        context_length = int(row["context_length"] or 1)
    except ValueError as err:
        raise ResultsError(f"{where}: score {row['score']!r} and context_length "
                           f"{row['context_length']!r} must be numbers") from err
    if not math.isfinite(score):
        raise ResultsError(f"{where}: score {row['score']!r} is not finite")
    if row["success"] not in ("0", "1"):
        raise ResultsError(f"{where}: success {row['success']!r} must be 0 or 1")
    fired = _json_list(row["fired"], "fired", where)
    recovered = _json_list(row["recovered"], "recovered", where)
    mode = row["mode"] + (f"+prefix@{row['takeover_stage']}" if row["prefix"] else "")
    key = GroupKey(row["task"], row["split"], mode, row["perturbation"], row["policy"],
                   context_length, setting_label(row))
    return Episode(key, row["train_seed"], score, row["success"] == "1", bool(fired),
                   bool(fired) and all(bool(r) for r in recovered),
                   "" if row.get("preset") == UNKNOWN else row.get("preset", ""))


def load_episodes(paths: Sequence[str | Path]) -> tuple[list[Episode], list[str]]:
    """Every episode of the results CSVs, and notes on what was skipped.

    An episode whose key (:data:`ltbench.core.results.KEY_COLUMNS`) appeared in an
    earlier row or file is counted once. Raises :class:`ResultsError` for a
    missing, empty or malformed file, or when there are no episodes at all.
    """
    if not paths:
        raise ResultsError("no results files given")
    seen: set[tuple[str, ...]] = set()
    episodes: list[Episode] = []
    duplicates = 0
    for path in map(Path, paths):
        for line, row in enumerate(_read_file(path), start=2):
            key = row_key(row)
            if key in seen:
                duplicates += 1
                continue
            seen.add(key)
            episodes.append(_parse(row, f"{path} line {line}"))
    if not episodes:
        raise ResultsError(f"no episodes in {', '.join(map(str, paths))} (header only)")
    notes = [f"{duplicates} duplicate rows (same episode key) counted once"] if duplicates else []
    return episodes, notes


# ------------------------------------------------------------- statistics
def summarise(episodes: Iterable[Episode], confidence: float = 0.95,
              n_resamples: int = DEFAULT_RESAMPLES, seed: int = 0) -> list[GroupSummary]:
    """One :class:`GroupSummary` per group, sorted by task, ..., context length."""
    groups: dict[GroupKey, list[Episode]] = defaultdict(list)
    for e in episodes:
        groups[e.key].append(e)
    out = []
    for key in sorted(groups):
        eps = groups[key]
        seeds = [e.train_seed for e in eps]
        score = bootstrap_interval([e.score for e in eps], groups=seeds, confidence=confidence,
                                   n_resamples=n_resamples, seed=seed)
        successes = sum(e.success for e in eps)
        fired = [e for e in eps if e.fired]
        recovered = sum(e.recovered for e in fired)
        out.append(GroupSummary(
            key, len(set(seeds)), score, successes,
            proportion_interval(successes, len(eps), confidence), len(fired), recovered,
            proportion_interval(recovered, len(fired), confidence) if fired else None,
        ))
    return out


def detect_preset(episodes: Iterable[Episode], flag: str | None = None) -> str | None:
    """The preset the rows come from: their ``preset`` column, else ``flag``.

    Raises :class:`ResultsError` when the flag contradicts the column.
    """
    found = sorted({e.preset for e in episodes} - {""})
    if flag is not None and found and found != [flag]:
        raise ResultsError(f"--preset {flag} but the rows say preset {', '.join(found)}")
    if found:
        return ",".join(found)
    return flag


def preset_label(preset: str | None) -> str:
    """The title suffix: ``" — smoke test (tiny preset)"`` for tiny, else the preset."""
    if preset is None:
        return ""
    if "tiny" in preset.split(","):
        return " — smoke test (tiny preset)"
    return f" ({preset} preset)"


# ------------------------------------------------------------------- plots
def _condition_label(condition: tuple[str, str, str, str, str]) -> str:
    task, split, mode, perturbation, setting = condition
    parts = [task, *([f"{split} configs"] if split else []), mode]
    if perturbation:
        parts.append(f"perturb {perturbation}")
    if setting:
        parts.append(setting)
    return " · ".join(parts)


def is_reference(policy: str, context_lengths: set[int]) -> bool:
    """Whether a policy's rows are drawn as a reference line: one of
    :data:`REFERENCE_LINES`, at one context length."""
    return policy in REFERENCE_LINES and len(context_lengths) == 1


def error_bars(intervals: Sequence[Interval]) -> list[list[float]]:
    """Matplotlib's ``yerr`` of ``intervals``: how far each reaches below and above its mean."""
    return [[max(0.0, i.mean - i.low) for i in intervals],
            [max(0.0, i.high - i.mean) for i in intervals]]


def reference_line(ax: Any, policy: str, interval: Interval, note: str = "") -> None:
    """A reference policy across a panel: its mean as a line in its
    :data:`REFERENCE_LINES` style (labelled with its label and ``note``),
    its interval shaded."""
    label, color, style = REFERENCE_LINES[policy]
    ax.axhline(interval.mean, color=color, linestyle=style, linewidth=1.2, label=label + note)
    ax.axhspan(interval.low, interval.high, color=color, alpha=0.1, linewidth=0)


def context_axis(ax: Any, ticks: Sequence[int]) -> None:
    """A log2 context-length x axis, ticked at ``ticks`` (a single tick gets
    an octave either side)."""
    ax.set_xscale("log", base=2)
    ax.set_xticks(ticks, labels=[str(t) for t in ticks])
    ax.minorticks_off()
    if len(ticks) == 1:
        ax.set_xlim(ticks[0] / 2, ticks[0] * 2)
    ax.set_xlabel("context length (timesteps, log2 axis)")


def _by_condition(summaries: Sequence[GroupSummary],
                  ) -> dict[tuple[str, str, str, str, str], dict[str, list[GroupSummary]]]:
    panels: dict[tuple[str, str, str, str, str], dict[str, list[GroupSummary]]] = {}
    for s in summaries:
        panels.setdefault(s.key.condition, {}).setdefault(s.key.policy, []).append(s)
    return panels


def _scaling_panel(ax: Any, policies: Mapping[str, list[GroupSummary]],
                   ticks: list[int]) -> None:
    curves = 0
    for policy, groups in sorted(policies.items()):
        groups = sorted(groups, key=lambda s: s.key.context_length)
        if is_reference(policy, {s.key.context_length for s in groups}):
            reference_line(ax, policy, groups[0].score)
            continue
        intervals = [s.score for s in groups]
        ax.errorbar([s.key.context_length for s in groups], [i.mean for i in intervals],
                    yerr=error_bars(intervals), marker="o", capsize=3, label=policy,
                    color=curve_color(curves))
        curves += 1
    context_axis(ax, ticks)
    ax.set_ylabel("mean score (95% CI)")
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")  # off the data
    _unit_ylim(ax, [s for groups in policies.values() for s in groups])


def _curve_lengths(policies: Mapping[str, list[GroupSummary]]) -> set[int]:
    """The context lengths of a panel's curves (policies not drawn as references)."""
    return {s.key.context_length for p, groups in policies.items()
            if not is_reference(p, {g.key.context_length for g in groups}) for s in groups}


def plot_context_scaling(summaries: Sequence[GroupSummary], preset: str | None = None) -> Figure:
    """Score against context length, one panel per task condition that has a
    curve (every condition when none has: then the plot holds references only)."""
    from matplotlib.figure import Figure

    panels = sorted(_by_condition(summaries).items())
    with_curves = [(c, p) for c, p in panels if _curve_lengths(p)]
    panels = with_curves or panels
    ticks = sorted(set().union(*(_curve_lengths(p) for _, p in panels))
                   or {s.key.context_length for s in summaries})
    cols = min(3, len(panels))
    rows = math.ceil(len(panels) / cols)
    fig = Figure(figsize=(7.2 * cols, 3.8 * rows + 0.6), layout="constrained")
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, (condition, policies) in zip(axes, panels, strict=False):
        _scaling_panel(ax, policies, ticks)
        ax.set_title(_condition_label(condition), fontsize="medium")
    for ax in axes[len(panels):]:
        ax.set_visible(False)
    note = "" if with_curves else " (no policy beyond the reference policies)"
    fig.suptitle(f"Context scaling{preset_label(preset)}{note}")
    return fig


def _bar_label(policy: str, groups: Sequence[GroupSummary]) -> tuple[str, GroupSummary]:
    """A policy's bar: its group at the longest context length it was run at."""
    longest = max(groups, key=lambda s: s.key.context_length)
    if is_reference(policy, {s.key.context_length for s in groups}):
        return REFERENCE_LINES[policy][0], longest
    return f"{policy} (L={longest.key.context_length})", longest


def plot_task_bars(summaries: Sequence[GroupSummary], preset: str | None = None) -> Figure:
    """Per-task bars per policy with interval error bars (sequence policies at
    their longest context length; a task's bars are packed side by side)."""
    from matplotlib.figure import Figure

    panels = sorted(_by_condition(summaries).items())
    bars: dict[str, tuple[str | None, list[float], list[GroupSummary]]] = {}
    widest = max(len(policies) for _, policies in panels)
    width = 0.8 / widest
    for x, (_, policies) in enumerate(panels):
        for i, (policy, groups) in enumerate(sorted(policies.items())):
            label, group = _bar_label(policy, groups)
            line = REFERENCE_LINES.get(policy)
            color = line[1] if line is not None and label == line[0] else None
            entry = bars.setdefault(label, (color, [], []))
            entry[1].append(x + (i - (len(policies) - 1) / 2) * width)
            entry[2].append(group)
    fig = Figure(figsize=(min(24.0, max(6.0, 2.5 + 0.4 * len(panels) * widest)), 4.5),
                 layout="constrained")
    ax = fig.subplots()
    for label, (color, xs, groups) in bars.items():
        intervals = [g.score for g in groups]
        ax.bar(xs, [i.mean for i in intervals], width * 0.95, yerr=error_bars(intervals),
               capsize=3, label=label, color=color, edgecolor="black", linewidth=0.5)
    ax.set_xticks(range(len(panels)),
                  labels=[_condition_label(c).replace(" · ", "\n") for c, _ in panels])
    ax.set_ylabel("mean score (95% CI)")
    _unit_ylim(ax, summaries)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize="small")
    fig.suptitle(f"Score per task and policy{preset_label(preset)}")
    return fig


def _unit_ylim(ax: Any, summaries: Sequence[GroupSummary]) -> None:
    """Scores in [0, 1] get the whole [0, 1] axis, so panels compare at a glance."""
    if all(0.0 <= v <= 1.0 for s in summaries for v in s.score[:3]):
        ax.set_ylim(-0.05, 1.05)


def save_figure(fig: Figure, stem: Path) -> tuple[Path, Path]:
    """Write ``stem.png`` and ``stem.svg`` (text kept as text, no date stamp)."""
    import matplotlib

    png, svg = stem.with_suffix(".png"), stem.with_suffix(".svg")
    fig.savefig(png, dpi=150)
    with matplotlib.rc_context({"svg.fonttype": "none", "svg.hashsalt": "ltbench"}):
        fig.savefig(svg, metadata={"Date": None})
    return png, svg


# ------------------------------------------------------------------ tables
def _cell(value: Any) -> str:
    if value is None:
        return ""
    return repr(value) if isinstance(value, float) else str(value)


def write_summary_csv(summaries: Sequence[GroupSummary], path: Path) -> Path:
    with path.open("w", newline="") as f:
        writer = csv.writer(f, lineterminator="\n")
        writer.writerow(SUMMARY_COLUMNS)
        for s in summaries:
            row = s.as_row()
            writer.writerow([_cell(row[c]) for c in SUMMARY_COLUMNS])
    return path


def _md(text: str) -> str:
    return text.replace("|", "\\|") or "—"


def _markdown_row(s: GroupSummary) -> str:
    k = s.key
    recovered = (f"{s.recovered}/{s.fired} {s.recovery.format(2)}" if s.recovery is not None
                 else "—")
    cells = [k.task, k.split, k.mode, k.perturbation, k.setting, k.policy, str(k.context_length),
             str(s.episodes), str(s.train_seeds), s.score.format(3),
             f"{s.successes}/{s.episodes}", recovered]
    return "| " + " | ".join(_md(c) for c in cells) + " |"


def render_markdown(summaries: Sequence[GroupSummary], *, preset: str | None,
                    sources: Sequence[str], notes: Sequence[str], confidence: float,
                    n_resamples: int, seed: int) -> str:
    pct = f"{100 * confidence:g}%"
    lines = ["# ltbench report", ""]
    if preset is not None:
        lines += [f"Preset: {preset}{preset_label(preset)}.", ""]
    lines += [
        f"Sources: {', '.join(sources)}; {sum(s.episodes for s in summaries)} episodes in "
        f"{len(summaries)} groups.", "",
        f"Mean score with a {pct} percentile bootstrap interval, resampling training seeds "
        f"and then episodes ({n_resamples} resamples, seed {seed}); full successes and "
        f"recoveries as k/n with a {pct} Wilson interval. \"recovered\" counts the episodes "
        "that recovered from every perturbation that fired, out of those where one fired "
        "(the `fired` column); — where none fired.", "",
        "| task | split | mode | perturbation | setting | policy | context | episodes "
        f"| train seeds | mean score [{pct} CI] | full successes | recovered [{pct} CI] |",
        "|" + "---|" * 12,
        *(_markdown_row(s) for s in summaries),
    ]
    few = sum(s.train_seeds < MIN_OFFICIAL_SEEDS for s in summaries)
    all_notes = list(notes)
    if few:
        all_notes.append(f"{few} of {len(summaries)} groups have fewer than "
                         f"{MIN_OFFICIAL_SEEDS} training seeds (official numbers use at least "
                         f"{MIN_OFFICIAL_SEEDS}; policies that are not trained count as one)")
    if all_notes:
        lines += ["", "Notes:", *(f"- {n}" for n in all_notes)]
    lines += ["", "Plots:", *(f"- [{p}]({p}.svg) ([png]({p}.png))" for p in PLOTS), ""]
    return "\n".join(lines)


# ------------------------------------------------------------------ driver
def make_report(paths: Sequence[str | Path], out: str | Path, *, preset: str | None = None,
                confidence: float = 0.95, n_resamples: int = DEFAULT_RESAMPLES,
                seed: int = 0) -> Report:
    """Read ``paths``, write ``report.md``, ``summary.csv`` and the plots to ``out``."""
    episodes, notes = load_episodes(paths)
    found = detect_preset(episodes, preset)
    summaries = summarise(episodes, confidence, n_resamples, seed)
    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    files = {"report": folder / "report.md", "summary": folder / "summary.csv"}
    figures = {"context_scaling": plot_context_scaling(summaries, found),
               "task_bars": plot_task_bars(summaries, found)}
    for name, fig in figures.items():
        files[f"{name}_png"], files[f"{name}_svg"] = save_figure(fig, folder / name)
    write_summary_csv(summaries, files["summary"])
    files["report"].write_text(render_markdown(
        summaries, preset=found, sources=[str(p) for p in paths], notes=notes,
        confidence=confidence, n_resamples=n_resamples, seed=seed))
    return Report(summaries, found, files, notes, figures)

"""``ltbench leaderboard build``: the board as Markdown and a static HTML page.

From every ``BOARD/<id>/entry.json`` (:mod:`ltbench.leaderboard.evaluate`) it writes,
under ``--out``:

- ``leaderboard.md`` and ``index.html``: a scores table (per task: mean
  score with its 95% bootstrap interval and full successes k/n with their
  count) and a memory-and-cost table (probe accuracy with its Wilson
  interval, per-step latency at each timed context position, parameter
  count, code revision, failed episodes, a link to the entry's raw CSV);
  official entries first, then by mean score;
- ``scaling.png`` and ``scaling.svg``: mean score per task and probe
  accuracy against each entry's claimed context length (entries at the same
  length side by side); references (:mod:`ltbench.leaderboard.references`: the
  expert, random and the stage oracle, ltbench's own policies run
  in-process) as dashed lines across, their intervals as bands;
- ``entries/<id>/episodes.csv`` (and ``probe.csv``): copies of the raw CSVs
  the pages link to.

All text that comes from a submission is escaped: HTML-escaped (quotes
too) in the page, HTML- and Markdown-escaped in the Markdown, and ``$``
escaped in plot labels (matplotlib would read it as math). The page has no
script. An entry whose ``entry.json`` cannot be read is listed as such,
never fatal.
"""

from __future__ import annotations

import html
import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

from ltbench.leaderboard.evaluate import ENTRY_FILE

PLOT_STEM = "scaling"
REFERENCE_STYLES = (("0.1", "--"), ("0.45", ":"), ("0.65", "-."))
"""(colour, line style) of the references' lines, in board order."""
LABEL_MAX = 40


@dataclass(frozen=True)
class Board:
    entries: list[dict[str, Any]]
    """Readable entries, official first, then by mean score (best first)."""
    unreadable: list[str]
    """``"<folder>: <reason>"`` for each entry that could not be read."""

    @property
    def tasks(self) -> list[str]:
        return sorted({t for e in self.entries for t in e["tasks"]})


def load_board(board: str | Path) -> Board:
    root = Path(board)
    entries, unreadable = [], []
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) \
        if root.is_dir() else []
    for folder in folders:
        try:
            doc = json.loads((folder / ENTRY_FILE).read_text())
            for key in ("id", "name", "tasks", "evaluation", "mean_score"):
                if key not in doc:
                    raise ValueError(f"no {key!r}")
        except (OSError, ValueError) as err:
            unreadable.append(f"{folder.name}: {err}")
            continue
        doc["_folder"] = folder
        doc["id"] = folder.name  # the folder, not the file, names the entry (and its paths)
        entries.append(doc)
    entries.sort(key=lambda e: (not e["evaluation"]["official"], -float(e["mean_score"]),
                                str(e["name"])))
    return Board(entries, unreadable)


# ------------------------------------------------------------------- cells
def _interval(d: dict[str, Any] | None, keys: tuple[str, str, str] = ("mean", "low", "high"),
              ) -> str:
    if not d or d.get(keys[0]) is None:
        return "—"
    return f"{d[keys[0]]:.3f} [{d[keys[1]]:.3f}, {d[keys[2]]:.3f}]"


def _score_cell(entry: dict[str, Any], task: str) -> str:
    t = entry["tasks"].get(task)
    if t is None:
        return "—"
    cell = f"{_interval(t['score'])}, {t['successes']}/{t['episodes']}"
    failed = sum(t["failures"].values())
    return cell + (f" ({failed} failed)" if failed else "")


def _probe_cell(entry: dict[str, Any], task: str) -> str:
    p = entry.get("probe", {}).get(task)
    if p is None:
        return "—"
    if "error" in p:
        return f"failed: {p['error']}"
    if p.get("accuracy") is None:
        return "no decisions"
    return (f"{_interval(p, ('accuracy', 'accuracy_low', 'accuracy_high'))}, "
            f"n={p['decisions']}")


def _latency_cell(entry: dict[str, Any]) -> str:
    lat = entry.get("latency_ms", {})
    if "error" in lat:
        return f"failed: {lat['error']}"
    positions = [k for k in lat if k.isdigit()]
    return " / ".join(f"{lat[k]:.2f} @{k}" for k in sorted(positions, key=int)) or "—"


def _evaluation_cell(entry: dict[str, Any]) -> str:
    ev = entry["evaluation"]
    tasks = ", ".join(t.removeprefix("ltbench/") for t in ev["tasks"])
    if entry.get("reference"):
        return f"reference (ltbench's own, in-process): {ev['split']} split, " \
               f"{ev['episodes']} episodes, {tasks}"
    if ev["official"]:
        return "official"
    return f"unofficial: {ev['split']} split, {ev['episodes']} episodes, {tasks}"


def _score_rows(board: Board) -> tuple[list[str], list[list[str]]]:
    head = ["Submission", "Authors", "Evaluation", "Context", "Hz",
            *[t.removeprefix("ltbench/") for t in board.tasks]]
    rows = [[e["name"], ", ".join(e["authors"]), _evaluation_cell(e), str(e["context_length"]),
             f"{e['control_hz']:g}", *[_score_cell(e, t) for t in board.tasks]]
            for e in board.entries]
    return head, rows


def _cost_rows(board: Board) -> tuple[list[str], list[list[str]]]:
    head = ["Submission", *[f"Probe {t.removeprefix('ltbench/')}" for t in board.tasks],
            "Latency ms @ position", "Parameters", "Failed episodes", "Code revision", "Raw CSV"]
    rows = [[e["name"], *[_probe_cell(e, t) for t in board.tasks], _latency_cell(e),
             f"{e.get('parameter_count', 0):,}", str(e.get("failures", 0)),
             str(e.get("code_revision", "")), f"entries/{e['id']}/episodes.csv"]
            for e in board.entries]
    return head, rows


# ---------------------------------------------------------------- Markdown
_MD_SPECIAL = re.compile(r"([\\`*_{}\[\]|~])")


def md_escape(text: str) -> str:
    """Text safe in a Markdown table cell: HTML-escaped, Markdown specials backslashed."""
    return _MD_SPECIAL.sub(r"\\\1", html.escape(str(text), quote=True)).replace("\n", " ")


def render_markdown(board: Board) -> str:
    lines = ["# ltbench leaderboard", "",
             "Scores: mean rubric score [95% bootstrap interval], full successes k/n. "
             "Official entries are evaluated on the test split with the default plan.", ""]
    for title, (head, rows) in (("Scores", _score_rows(board)),
                                ("Memory and cost", _cost_rows(board))):
        lines += [f"## {title}", "", "| " + " | ".join(md_escape(h) for h in head) + " |",
                  "|" + "---|" * len(head)]
        for row in rows:
            cells = [md_escape(c) for c in row]
            if title == "Memory and cost":
                cells[-1] = f"[CSV]({quote(row[-1])})"
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += [f"![context scaling of the entries]({PLOT_STEM}.png)", ""]
    lines += [f"- unreadable entry {md_escape(u)}" for u in board.unreadable]
    return "\n".join(lines) + "\n"


# -------------------------------------------------------------------- HTML
def _esc(text: Any) -> str:
    return html.escape(str(text), quote=True)


def _html_table(head: list[str], rows: list[list[str]], table_id: str, link_last: bool) -> str:
    out = [f'<table id="{table_id}">', "<thead><tr>" +
           "".join(f"<th>{_esc(h)}</th>" for h in head) + "</tr></thead>", "<tbody>"]
    for row in rows:
        cells = [f"<td>{_esc(c)}</td>" for c in row]
        if link_last:
            cells[-1] = f'<td><a href="{_esc(quote(row[-1]))}">CSV</a></td>'
        out.append('<tr class="entry">' + "".join(cells) + "</tr>")
    out += ["</tbody>", "</table>"]
    return "\n".join(out)


_CSS = """
body { font-family: sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin-bottom: 2em; }
th, td { border: 1px solid #ccc; padding: 4px 8px; text-align: left; font-size: 14px; }
th { background: #eee; }
img { border: 1px solid #ccc; }
"""


def render_html(board: Board) -> str:
    parts = ["<!DOCTYPE html>", '<html lang="en">', "<head>", '<meta charset="utf-8">',
             "<title>ltbench leaderboard</title>", f"<style>{_CSS}</style>", "</head>", "<body>",
             "<h1>ltbench leaderboard</h1>",
             "<p>Mean rubric score [95% bootstrap interval], full successes k/n; probe "
             "accuracy [95% Wilson interval] at the aliased decisions (chance 0.5). "
             "Official entries: the default plan on the test split.</p>",
             "<h2>Scores</h2>", _html_table(*_score_rows(board), "scores", link_last=False),
             "<h2>Memory and cost</h2>", _html_table(*_cost_rows(board), "cost", link_last=True),
             "<h2>Context scaling</h2>",
             f'<img id="plot" src="{PLOT_STEM}.png" alt="context scaling of the entries" '
             'width="900">']
    if board.unreadable:
        parts.append("<ul>" + "".join(f"<li>unreadable entry {_esc(u)}</li>"
                                      for u in board.unreadable) + "</ul>")
    parts += ["</body>", "</html>"]
    return "\n".join(parts) + "\n"


# -------------------------------------------------------------------- plot
def plot_label(name: str) -> str:
    """An entry's name as a matplotlib label: shortened, ``$`` escaped."""
    short = name if len(name) <= LABEL_MAX else name[:LABEL_MAX - 1] + "…"
    return short.replace("$", r"\$")


def _side_by_side(entries: list[dict[str, Any]], spread: float = 0.5) -> dict[str, float]:
    """Each entry's x on the log2 axis: entries that claim the same context
    length are spread over ``spread`` octaves around it, so none hides another."""
    out: dict[str, float] = {}
    for length in {int(e["context_length"]) for e in entries}:
        same = [e for e in entries if int(e["context_length"]) == length]
        for k, e in enumerate(same):
            offset = spread * (k / (len(same) - 1) - 0.5) if len(same) > 1 else 0.0
            out[e["id"]] = length * 2 ** offset
    return out


def plot_scaling(board: Board, stem: Path) -> tuple[Path, Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = board.tasks
    height = 3.4 + 0.22 * -(-len(board.entries) // 3)  # room for the legend's rows
    fig, axes = plt.subplots(1, len(tasks) + 1, figsize=(4.5 * (len(tasks) + 1), height),
                             squeeze=False)
    placed = _side_by_side([e for e in board.entries if not e.get("reference")])
    submissions = [e["id"] for e in board.entries if not e.get("reference")]
    references = [e["id"] for e in board.entries if e.get("reference")]
    for entry in board.entries:
        label = plot_label(entry["name"])
        reference = bool(entry.get("reference"))
        if reference:  # greys, one line style each
            k = references.index(entry["id"])
            color = REFERENCE_STYLES[k % len(REFERENCE_STYLES)][0]
            style = REFERENCE_STYLES[k % len(REFERENCE_STYLES)][1]
        else:
            color, style = f"C{submissions.index(entry['id']) % 10}", ""
        x = placed.get(entry["id"], entry["context_length"])
        probes = {task: p for task, p in entry.get("probe", {}).items()
                  if p.get("accuracy") is not None}
        points = [(ax, entry["tasks"][task]["score"], "mean", "low", "high", "o", label)
                  for ax, task in zip(axes[0], tasks, strict=False) if task in entry["tasks"]]
        points += [(axes[0][-1], p, "accuracy", "accuracy_low", "accuracy_high", "s",
                    f"{label} ({task.removeprefix('ltbench/')})") for task, p in probes.items()]
        for ax, d, mid, low, high, marker, text in points:
            if reference:
                ax.axhline(d[mid], color=color, linestyle=style, linewidth=1.4, label=text)
                ax.axhspan(d[low], d[high], color=color, alpha=0.10, linewidth=0)
            else:
                ax.errorbar([x], [d[mid]], yerr=[[d[mid] - d[low]], [d[high] - d[mid]]],
                            fmt=marker, color=color, capsize=4, markersize=8, label=text)
    lengths = sorted({int(e["context_length"]) for e in board.entries
                      if not e.get("reference")}) or [1]
    for ax, title in zip(axes[0], [*tasks, "memory probe"], strict=True):
        ax.set_xscale("log", base=2)
        ax.set_xlim(lengths[0] / 2, lengths[-1] * 2)
        ax.set_xticks(lengths, [str(n) for n in lengths])
        ax.minorticks_off()
        ax.set_ylim(-0.05, 1.05)
        ax.set_xlabel("claimed context length (timesteps)")
        ax.set_title(title.removeprefix("ltbench/"))
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("mean score [95% CI]")
    axes[0][-1].axhline(0.5, color="gray", linestyle="--", label="chance")
    axes[0][-1].set_ylabel("aliased-decision accuracy [95% CI]")
    handles, labels = axes[0][0].get_legend_handles_labels()
    columns = min(3, len(labels)) or 1
    legend_rows = -(-len(labels) // columns)
    if handles:
        fig.legend(handles, labels, loc="lower center", ncol=columns, fontsize=8)
    fig.tight_layout(rect=(0, min(0.5, (0.12 + 0.22 * legend_rows) / height), 1, 1))
    png, svg = stem.with_suffix(".png"), stem.with_suffix(".svg")
    fig.savefig(png, dpi=100)
    fig.savefig(svg)
    plt.close(fig)
    return png, svg


# ------------------------------------------------------------------- build
def build(board: str | Path, out: str | Path) -> dict[str, Path]:
    """Write the pages, the plot and the CSV copies; returns what was written."""
    data = load_board(board)
    target = Path(out)
    target.mkdir(parents=True, exist_ok=True)
    for entry in data.entries:
        dest = target / "entries" / entry["id"]
        dest.mkdir(parents=True, exist_ok=True)
        for name in entry.get("files", {}).values():
            src = entry["_folder"] / name
            if src.is_file():
                shutil.copyfile(src, dest / Path(name).name)
    png, svg = plot_scaling(data, target / PLOT_STEM)
    md = target / "leaderboard.md"
    md.write_text(render_markdown(data))
    page = target / "index.html"
    page.write_text(render_html(data))
    return {"markdown": md, "html": page, "plot": png, "plot_svg": svg}

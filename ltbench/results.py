"""The results CSV (DESIGN 7): one row per episode, standard library only.

Rows are appended atomically: each row is one ``write`` of one line to a
file opened with ``O_APPEND`` under an exclusive ``flock``, then flushed to
disk, so concurrent writers never interleave and a killed writer leaves
either the whole row or none of it. :func:`read_rows` skips a torn line
(a writer killed mid-``write`` on an unusual filesystem) rather than fail,
and the next append first ends a torn tail with a newline, so the row after
it is whole.

Expert-prefix episodes (``ltbench eval --expert-prefix``,
:func:`ltbench.vector_eval.run_prefix_episodes`) fill four columns that full
episodes leave empty: ``prefix`` (``expert``), ``takeover_stage`` (the stage
at whose start the policy took over; both are part of an episode's key, so
a prefix episode never stands in for the full episode of the same seed),
``takeover_step`` (the episode step at which it took over) and
``takeover_completed`` (1 when the policy completed that stage). They came
after the first schema (:data:`ADDED_COLUMNS`): a file written before them
still reads (they read as empty) and still takes rows that leave them
empty, in its own column order.
"""

from __future__ import annotations

import csv
import fcntl
import io
import json
import os
import platform
import subprocess
from collections.abc import Iterable, Mapping
from functools import cache
from pathlib import Path
from typing import Any

from ltbench.errors import ConfigError

COLUMNS = (
    "task", "config", "split", "mode", "perturbation", "prefix", "takeover_stage", "policy",
    "context_length", "train_seed", "eval_seed", "score", "success", "stages", "steps",
    "takeover_step", "takeover_completed", "wall_s", "latency_ms_mean", "latency_ms_p95",
    "fired", "recovered", "sha256",
    "ltbench_version", "code_revision", "mujoco_version", "renderer", "hostname",
)
KEY_COLUMNS = ("task", "config", "split", "mode", "perturbation", "prefix", "takeover_stage",
               "policy", "context_length", "train_seed", "eval_seed")
"""The columns that identify an episode: a rerun skips rows whose key exists."""
PREFIX_COLUMNS = ("prefix", "takeover_stage", "takeover_step", "takeover_completed")
"""What an expert-prefix episode fills and a full episode leaves empty."""
ADDED_COLUMNS = PREFIX_COLUMNS
"""Columns added after the first schema: a file may lack them (module docstring)."""


@cache
def provenance() -> dict[str, str]:
    """Versions and revision recorded in every row."""
    import mujoco

    import ltbench

    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, timeout=5,
            cwd=Path(__file__).resolve().parent,
        ).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        rev = "unknown"
    return {
        "ltbench_version": ltbench.__version__,
        "code_revision": rev,
        "mujoco_version": mujoco.__version__,
        "renderer": os.environ.get("MUJOCO_GL", "egl"),
        "hostname": platform.node(),
    }


def _cell(value: Any) -> str:
    if isinstance(value, bool):
        return str(int(value))
    if isinstance(value, list | dict | tuple):
        return json.dumps(value, separators=(",", ":"))
    if isinstance(value, float):
        return repr(value)
    return "" if value is None else str(value)


def format_row(row: Mapping[str, Any], columns: tuple[str, ...] = COLUMNS) -> str:
    unknown = set(row) - set(columns)
    if unknown:
        raise ValueError(f"unknown result columns {sorted(unknown)}; valid: {list(columns)}")
    full = {**{k: v for k, v in provenance().items() if k in columns}, **row}
    buf = io.StringIO()
    csv.writer(buf, lineterminator="\n").writerow([_cell(full.get(c)) for c in columns])
    return buf.getvalue()


def append_rows(path: str | os.PathLike[str], rows: Iterable[Mapping[str, Any]],
                columns: tuple[str, ...] = COLUMNS,
                key_columns: tuple[str, ...] | None = None) -> int:
    """Append rows atomically (header first if the file is new); returns the count.

    ``columns`` is the file's schema (another table, such as the probe's,
    passes its own). With ``key_columns``, a row whose key is already in the
    file, or earlier in ``rows``, is skipped, decided under the same lock.
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rows = list(rows)
    for r in rows:
        format_row(r, columns)  # unknown columns raise before the file is touched
    fd = os.open(p, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        written = _file_columns(p, columns, rows)
        lines = [format_row({k: v for k, v in r.items() if k in written}, written)
                 for r in rows]
        if key_columns is not None:
            seen = {row_key(r, key_columns) for r in read_rows(p, columns)}
            kept = []
            for row, line in zip(rows, lines, strict=True):
                key = row_key(row, key_columns)
                if key not in seen:
                    seen.add(key)
                    kept.append(line)
            lines = kept
        size = os.fstat(fd).st_size
        if size == 0:
            os.write(fd, (",".join(columns) + "\n").encode())
        elif os.pread(fd, 1, size - 1) != b"\n":
            # a writer killed mid-line left a torn tail: end it, so that it stays
            # a line of its own (skipped on read) and the next row is whole
            os.write(fd, b"\n")
        for line in lines:
            os.write(fd, line.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    return len(lines)


def _file_columns(path: Path, columns: tuple[str, ...],
                  rows: list[Mapping[str, Any]]) -> tuple[str, ...]:
    """The columns to write rows in: ``columns``, or those of the file's header
    when it was written before :data:`ADDED_COLUMNS` (the rows must leave the
    columns it lacks empty)."""
    header = file_header(path)
    if header is None or header == columns:
        return columns
    lacking = [c for c in columns if c not in header]
    if set(header) - set(columns) or set(lacking) - set(ADDED_COLUMNS):
        raise ConfigError(f"{path} has columns {list(header)}, not those of this table "
                          f"({list(columns)})")
    filled = sorted({c for r in rows for c in lacking if _cell(r.get(c)) != ""})
    if filled:
        raise ConfigError(f"{path} was written before the columns {filled}, which these "
                          f"rows fill: write them to a new file")
    return header


def file_header(path: str | os.PathLike[str]) -> tuple[str, ...] | None:
    """The column names of a CSV's header line (``None``: no file, or empty)."""
    p = Path(path)
    if not p.exists():
        return None
    with p.open(newline="") as f:
        header = next(csv.reader(f), None)
    return tuple(header) if header else None


def read_rows(path: str | os.PathLike[str],
              columns: tuple[str, ...] = COLUMNS) -> list[dict[str, str]]:
    """Every complete row of a results CSV (a torn last line is skipped), with
    every one of ``columns``: those the file lacks (:data:`ADDED_COLUMNS`, in a
    file written before them) read as empty."""
    p = Path(path)
    if not p.exists():
        return []
    text = p.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    reader = csv.DictReader(io.StringIO(text))
    rows = [r for r in reader if None not in r and None not in r.values()]
    lacking = [c for c in columns if c not in (reader.fieldnames or ())]
    return [{c: r.get(c, "") for c in columns} if lacking else r for r in rows
            if len(r) == len(columns) - len(lacking)]


def row_key(row: Mapping[str, Any],
            key_columns: tuple[str, ...] = KEY_COLUMNS) -> tuple[str, ...]:
    return tuple(_cell(row.get(c)) for c in key_columns)

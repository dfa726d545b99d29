"""The results CSV (DESIGN 7): one row per episode, standard library only.

Rows are appended atomically: each row is one ``write`` of one line to a
file opened with ``O_APPEND`` under an exclusive ``flock``, then flushed to
disk, so concurrent writers never interleave and a killed writer leaves
either the whole row or none of it. :func:`read_rows` skips a torn last line
(a writer killed mid-``write`` on an unusual filesystem) rather than fail.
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

COLUMNS = (
    "task", "config", "split", "mode", "perturbation", "policy", "context_length",
    "train_seed", "eval_seed", "score", "success", "stages", "steps", "wall_s",
    "latency_ms_mean", "latency_ms_p95", "fired", "recovered", "sha256",
    "ltbench_version", "code_revision", "mujoco_version", "renderer", "hostname",
)
KEY_COLUMNS = ("task", "config", "split", "mode", "perturbation", "policy", "context_length",
               "train_seed", "eval_seed")
"""The columns that identify an episode: a rerun skips rows whose key exists."""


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
    lines = [format_row(r, columns) for r in rows]
    fd = os.open(p, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        if key_columns is not None:
            seen = {row_key(r, key_columns) for r in read_rows(p, columns)}
            kept = []
            for row, line in zip(rows, lines, strict=True):
                key = row_key(row, key_columns)
                if key not in seen:
                    seen.add(key)
                    kept.append(line)
            lines = kept
        if os.fstat(fd).st_size == 0:
            os.write(fd, (",".join(columns) + "\n").encode())
        for line in lines:
            os.write(fd, line.encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    return len(lines)


def read_rows(path: str | os.PathLike[str],
              columns: tuple[str, ...] = COLUMNS) -> list[dict[str, str]]:
    """Every complete row of a results CSV (a torn last line is skipped)."""
    p = Path(path)
    if not p.exists():
        return []
    text = p.read_text()
    if text and not text.endswith("\n"):
        text = text[: text.rfind("\n") + 1]
    rows = list(csv.DictReader(io.StringIO(text)))
    return [r for r in rows if None not in r and len(r) == len(columns)]


def row_key(row: Mapping[str, Any],
            key_columns: tuple[str, ...] = KEY_COLUMNS) -> tuple[str, ...]:
    return tuple(_cell(row.get(c)) for c in key_columns)

"""The results CSV (DESIGN 7): one row per episode, standard library only.

Rows are appended atomically: each row is one ``write`` of one line to a
file opened with ``O_APPEND`` under an exclusive ``flock``, then flushed to
disk, so concurrent writers never interleave and a killed writer leaves
either the whole row or none of it. :func:`read_rows` skips a torn line
(a writer killed mid-``write`` on an unusual filesystem) rather than fail,
and the next append first ends a torn tail with a newline, so the row after
it is whole.

An episode's identity (:data:`KEY_COLUMNS`) is everything in its
specification that determines it: task (with its version), configuration,
split, mode, perturbation, policy, context length, training and evaluation
seeds, the setting it ran at (:data:`SETTING_COLUMNS`: control rate,
observation mode, preset, training steps) and, for an expert-prefix episode,
the prefix and takeover stage.

Expert-prefix episodes (``ltbench eval --expert-prefix``,
:func:`ltbench.evaluation.vector.run_prefix_episodes`) fill five columns that full
episodes leave empty: ``prefix`` (``expert``), ``takeover_stage`` (the stage
at whose start the policy took over), ``takeover_step`` (the episode step at
which it took over), ``takeover_completed`` (1 when the policy completed that
stage) and ``takeover_outcome`` (:data:`ltbench.core.types.TAKEOVER_OUTCOMES`:
completed, wrong_branch, motor_failure or broken_rule).

Columns came after the first schema (:data:`ADDED_COLUMNS`). A file written
before them still reads (they read as empty: unknown), still takes rows that
leave them empty, in its own column order, and is rewritten with the whole
header (atomically, by a rename) the first time a row fills one.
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

from ltbench.core.errors import ConfigError

COLUMNS = (
    "task", "config", "split", "mode", "perturbation", "prefix", "takeover_stage", "policy",
    "context_length", "train_seed", "eval_seed", "control_hz", "obs_mode", "preset",
    "train_steps", "score", "success", "stages", "steps",
    "takeover_step", "takeover_completed", "takeover_outcome", "wall_s", "latency_ms_mean",
    "latency_ms_p95", "fired", "recovered", "sha256",
    "ltbench_version", "code_revision", "mujoco_version", "renderer", "hostname",
)
SETTING_COLUMNS = ("control_hz", "obs_mode", "preset", "train_steps")
"""How the episode was run beyond its cell's name: the control rate, the
observation mode, the preset and the training steps (empty for a policy that
is not trained). Part of the key: rows of one setting never stand in for another's."""
KEY_COLUMNS = ("task", "config", "split", "mode", "perturbation", "prefix", "takeover_stage",
               "policy", "context_length", "train_seed", "eval_seed", *SETTING_COLUMNS)
"""The columns that identify an episode: a rerun skips rows whose key exists.
The code revision and library versions are recorded, not part of the key (a
commit must not orphan the rows already written); a change of an episode's
behaviour bumps the task's version (``-v0`` to ``-v1``), which is."""
PREFIX_COLUMNS = ("prefix", "takeover_stage", "takeover_step", "takeover_completed",
                  "takeover_outcome")
"""What an expert-prefix episode fills and a full episode leaves empty."""
ADDED_COLUMNS = ("prefix", "takeover_stage", "takeover_step", "takeover_completed",
                 *SETTING_COLUMNS, "takeover_outcome")
"""Columns added after the first schema: a file may lack them (module docstring)."""
UNKNOWN = "?"
"""The setting of a row written before :data:`SETTING_COLUMNS` (a report shows it as
unknown; no run's key matches it)."""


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
    file, or earlier in ``rows``, is skipped, decided under the same lock. A
    file written before some of :data:`ADDED_COLUMNS` that these rows fill is
    first rewritten with the whole header (:func:`_migrate`).
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    rows = list(rows)
    for r in rows:
        format_row(r, columns)  # unknown columns raise before the file is touched
    while True:
        fd = os.open(p, os.O_RDWR | os.O_APPEND | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            if os.fstat(fd).st_ino != _inode(p):
                continue  # another writer migrated the file while we waited: reopen
            written = _file_columns(p, columns, rows)
            if written is None:
                _migrate(p, columns)
                continue  # the lock is on the old file: take the new one's
            return _append_locked(fd, p, rows, columns, written, key_columns)
        finally:
            os.close(fd)


def _inode(path: Path) -> int:
    try:
        return os.stat(path).st_ino
    except FileNotFoundError:
        return -1


def _append_locked(fd: int, p: Path, rows: list[Mapping[str, Any]], columns: tuple[str, ...],
                   written: tuple[str, ...], key_columns: tuple[str, ...] | None) -> int:
    lines = [format_row({k: v for k, v in r.items() if k in written}, written) for r in rows]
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
    return len(lines)


def _file_columns(path: Path, columns: tuple[str, ...],
                  rows: list[Mapping[str, Any]]) -> tuple[str, ...] | None:
    """The columns to write rows in: ``columns``, or those of the file's header
    when it was written before some of :data:`ADDED_COLUMNS` and the rows
    leave those empty; ``None`` when the rows fill one (the file needs the
    whole header first)."""
    header = file_header(path)
    if header is None or header == columns:
        return columns
    lacking = [c for c in columns if c not in header]
    if set(header) - set(columns) or set(lacking) - set(ADDED_COLUMNS):
        raise ConfigError(f"{path} has columns {list(header)}, not those of this table "
                          f"({list(columns)})")
    if any(_cell(r.get(c)) != "" for r in rows for c in lacking):
        return None
    return header


def _migrate(path: Path, columns: tuple[str, ...]) -> None:
    """Rewrite ``path`` with the header ``columns``: its rows' missing
    :data:`SETTING_COLUMNS` read :data:`UNKNOWN` (``?``, so that they never
    match a run's key), their other missing fields empty. The new file is
    written beside it and renamed over it, so a kill leaves either the old
    file or the new one, never a mix; the caller holds the old file's lock,
    and a writer waiting on it reopens the new one."""
    header = file_header(path) or ()
    unknown = dict.fromkeys((c for c in SETTING_COLUMNS if c in columns and c not in header),
                            UNKNOWN)
    tmp = path.with_name(f".{path.name}.migrating")
    with tmp.open("w", newline="") as f:
        f.write(",".join(columns) + "\n")
        for row in read_rows(path, columns):
            f.write(format_row({**row, **unknown}, columns))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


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

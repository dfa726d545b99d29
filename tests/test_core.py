"""The core: registry, errors, presets and the results CSV."""

from __future__ import annotations

import multiprocessing as mp
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ltbench.core.errors import UnknownNameError
from ltbench.core.presets import preset
from ltbench.core.registry import policy_entry_points, task_id, task_specs
from ltbench.core.results import COLUMNS, append_rows, read_rows, row_key


def test_task_registry_accepts_names_with_and_without_prefix() -> None:
    assert task_id("Relay-v0") == task_id("ltbench/Relay-v0") == "ltbench/Relay-v0"
    assert "ltbench/Relay-v0" in task_specs()


def test_unknown_names_list_the_valid_ones_and_suggest_the_closest() -> None:
    with pytest.raises(UnknownNameError, match=r"Did you mean 'Relay-v0'.*Valid: Circuit-v0"):
        task_id("Rlay-v0")
    for typed, meant in [("GearBt", "GearBot-v1"), ("ltbench/PupGoCar", "PupGoCar-v0"),
                         ("circuit-v0", "Circuit-v0")]:
        with pytest.raises(UnknownNameError, match=f"Did you mean '{meant}'"):
            task_id(typed)
    with pytest.raises(ValueError, match=r"unknown preset .huge.*paper, small, tiny"):
        preset("huge")


def test_builtin_policies_are_registered_through_entry_points() -> None:
    assert {"expert", "random"} <= set(policy_entry_points())


def test_import_ltbench_registers_tasks_with_gymnasium_in_a_fresh_process() -> None:
    code = ("import gymnasium as gym, ltbench; e = gym.make('ltbench/Relay-v0'); "
            "o, _ = e.reset(seed=0); print(sorted(o))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120).stdout
    assert "proprio" in out and "objects" in out


def _row(i: int) -> dict[str, object]:
    return {"task": "ltbench/Relay-v0", "policy": "random", "eval_seed": i, "score": 0.25 * (i % 5),
            "success": i % 5 == 4, "stages": ["tap_b"], "steps": 10 + i}


def test_results_rows_round_trip_with_provenance(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    append_rows(path, [_row(i) for i in range(3)])
    append_rows(path, [_row(3)])
    rows = read_rows(path)
    assert [r["eval_seed"] for r in rows] == ["0", "1", "2", "3"]
    assert list(rows[0]) == list(COLUMNS)
    assert rows[2]["score"] == "0.5" and rows[0]["stages"] == '["tap_b"]'
    assert rows[0]["mujoco_version"] and rows[0]["ltbench_version"]
    assert path.read_text().count("task,config") == 1  # one header


def test_unknown_result_column_is_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown result columns"):
        append_rows(tmp_path / "r.csv", [{"taks": "x"}])


def test_a_torn_last_line_is_skipped(tmp_path: Path) -> None:
    path = tmp_path / "r.csv"
    append_rows(path, [_row(0), _row(1)])
    with path.open("a") as f:
        f.write("ltbench/Relay-v0,0,test")  # a writer killed mid-row
    assert [r["eval_seed"] for r in read_rows(path)] == ["0", "1"]
    # the next append ends the torn tail first: the row after it is whole
    append_rows(path, [_row(2)])
    rows = read_rows(path)
    assert [r["eval_seed"] for r in rows] == ["0", "1", "2"]
    assert rows[2]["task"] == "ltbench/Relay-v0" and rows[2]["steps"] == "12"
    assert rows[2]["hostname"] == rows[0]["hostname"]  # the last column too


def _writer(path: str, start: int) -> None:
    for i in range(start, start + 200):
        append_rows(path, [_row(i)])


def _two_writers(target: Any, path: str) -> None:
    """Run ``target(path, start)`` in two spawned processes at once (starts 0 and 1000)."""
    procs = [mp.get_context("spawn").Process(target=target, args=(path, k * 1000))
             for k in range(2)]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)


def test_concurrent_appends_never_interleave(tmp_path: Path) -> None:
    path = str(tmp_path / "r.csv")
    _two_writers(_writer, path)
    rows = read_rows(path)
    assert len(rows) == 400
    assert len({row_key(r) for r in rows}) == 400
    assert Path(path).read_text().count("task,config") == 1


def _setting_writer(path: str, start: int) -> None:
    for i in range(start, start + 100):
        append_rows(path, [{**_row(i), "control_hz": 5, "obs_mode": "state"}])


def test_concurrent_writers_migrating_an_old_file_lose_no_row(tmp_path: Path) -> None:
    from ltbench.core.results import ADDED_COLUMNS

    path = tmp_path / "r.csv"
    old = tuple(c for c in COLUMNS if c not in ADDED_COLUMNS)
    path.write_text(",".join(old) + "\n")
    append_rows(path, [_row(i) for i in range(10)], columns=COLUMNS)  # in the old columns
    assert path.read_text().splitlines()[0] == ",".join(old)
    _two_writers(_setting_writer, str(path))
    rows = read_rows(path)
    assert path.read_text().splitlines()[0] == ",".join(COLUMNS)  # migrated once, by one
    assert len(rows) == 210 and len({row_key(r) for r in rows}) == 210
    assert {r["control_hz"] for r in rows[:10]} == {"?"}
    assert {r["control_hz"] for r in rows[10:]} == {"5"}

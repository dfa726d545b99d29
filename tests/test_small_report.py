"""The `small` run's tables and plots (ltbench.reporting.small) on a made-up run."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from ltbench.core.results import append_rows
from ltbench.reporting import small

TASK = "ltbench/PupGoCar-v0"


def _row(policy: str, context: int, seed: str, eval_seed: int, completed: bool,
         outcome: str) -> dict[str, Any]:
    return {"task": TASK, "config": 0, "split": "test", "mode": "language",
            "perturbation": "none", "prefix": "expert", "takeover_stage": "hand_drill_left",
            "policy": policy, "context_length": context, "train_seed": seed,
            "eval_seed": eval_seed, "control_hz": 5, "obs_mode": "state", "preset": "small",
            "train_steps": 1500, "score": 0.7 if completed else 0.5,
            "success": False, "takeover_completed": completed, "takeover_outcome": outcome}


def _cell(folder: Path, policy: str, context: int, seed: str, wins: int, wrong: int,
          n: int = 10, probe_correct: int | None = None) -> None:
    outcomes = ["completed"] * wins + ["wrong_branch"] * wrong
    outcomes += ["motor_failure"] * (n - len(outcomes))
    append_rows(folder / "results.csv",
                [_row(policy, context, seed, 1_000_000 + i, o == "completed", o)
                 for i, o in enumerate(outcomes)])
    record: dict[str, Any] = {"policy": policy, "task": TASK, "context_length": context,
                              "train_seed": seed, "status": "ok"}
    if probe_correct is not None:
        name = f"probes/{policy}-L{context}-s{seed}.json"
        (folder / "probes").mkdir(exist_ok=True)
        decisions = [{"distance": 3 + i, "correct": i < probe_correct, "stage": "tighten",
                      "alt_stage": "hand_over" if i % 2 else "drill_on"} for i in range(20)]
        (folder / name).write_text(json.dumps({"mode": "language", "accuracy": 0.0,
                                               "by_decision": decisions}))
        record["probe"] = name
    with (folder / "cells.jsonl").open("a") as f:
        f.write(json.dumps(record) + "\n")


@pytest.fixture
def root(tmp_path: Path) -> Path:
    folder = tmp_path / "small" / "pupgocar"
    folder.mkdir(parents=True)
    _cell(folder, "expert", 1, "", 10, 0)
    _cell(folder, "single_step", 1, "0", 2, 5, probe_correct=10)
    _cell(folder, "single_step", 1, "1", 4, 3, probe_correct=10)
    _cell(folder, "oracle_stage", 1, "0", 8, 0, probe_correct=20)
    _cell(folder, "robottt", 16, "0", 3, 4, probe_correct=11)
    _cell(folder, "robottt", 900, "0", 7, 1, probe_correct=19)
    return tmp_path


def test_takeover_table_pools_seeds_and_shows_each(root: Path) -> None:
    table = small.takeover_table(root)
    (line,) = [x for x in table.splitlines() if "| single_step |" in x]
    assert "6/20" in line and "s0 2/10, s1 4/10" in line
    assert "wrong branch 8, motor failure 6" in line  # completed 6, wrong 5 + 3, motor 3 + 3
    assert "0.500 [" in line and "(40)" in line  # the two seeds' probes pooled: 20 of 40
    lines = table.splitlines()
    order = [x.split("|")[3].strip() for x in lines[2:]]
    assert order == ["expert", "single_step", "oracle_stage", "robottt", "robottt"]
    assert "| robottt | 16 |" in table and "| robottt | 900 |" in table
    assert "| expert | - |" in table


def test_gaps_use_the_longest_context_against_single_step(root: Path) -> None:
    table = small.gap_table(root)
    oracle = next(x for x in table.splitlines() if "memory gap" in x)
    assert oracle.split("|")[5].strip().startswith("0.500 [")  # 8/10 - 6/20
    robottt = next(x for x in table.splitlines() if "| robottt |" in x)
    assert "| 900 |" in robottt and robottt.split("|")[5].strip().startswith("0.400 [")


def test_paper_table_says_what_was_not_run(root: Path) -> None:
    table = small.paper_table(root)
    assert "| gdn | 0 of 1 | not run | 0.56 |" in table
    assert "| robottt | 1 of 1 | 0.700 | 0.79 |" in table
    assert "L900 0.700" in table and "L16 0.300" in table


def test_stage_table_counts_each_stages_outcomes(root: Path) -> None:
    lines = small.stage_table(root).splitlines()
    assert lines[0] == "| PupGoCar-v0: policy | context | `hand_drill_left` |"
    # completed / wrong branch / other failures, pooled over training seeds
    assert "| single_step | 1 | 6 / 8 / 6 |" in lines
    assert "| robottt | 900 | 7 / 1 / 2 |" in lines and "| expert | - | 10 / 0 / 0 |" in lines


def test_probe_pair_table_splits_the_pooled_accuracy_by_decision(root: Path) -> None:
    lines = small.probe_pair_table(root).splitlines()
    assert lines[0] == ("| PupGoCar-v0: policy | context | `tighten` not `drill_on` | "
                        "`tighten` not `hand_over` |")
    # single_step: seeds 0 and 1 pooled, the first 10 of each seed's 20 correct
    assert "| single_step | 1 | 10/20 | 10/20 |" in lines
    assert "| robottt | 16 | 6/10 | 5/10 |" in lines  # 11 correct: 0, 2, ..., 10 and 1, ..., 9
    assert not any(line.startswith("| expert") for line in lines)  # never probed


def test_a_decision_between_two_targets_of_one_stage_says_so(tmp_path: Path) -> None:
    folder = tmp_path / "small" / "circuit"
    folder.mkdir(parents=True)
    _cell(folder, "single_step", 1, "0", 0, 0, probe_correct=5)
    probe = folder / "probes" / "single_step-L1-s0.json"
    record = json.loads(probe.read_text())
    for decision in record["by_decision"]:  # one stage, two targets (Circuit's one-shot pairs)
        decision["alt_stage"] = decision["stage"]
    probe.write_text(json.dumps(record))
    lines = small.probe_pair_table(tmp_path).splitlines()
    assert lines[0] == "| PupGoCar-v0: policy | context | `tighten`, another target |"
    assert "| single_step | 1 | 5/20 |" in lines


def test_an_empty_run_renders_a_placeholder(tmp_path: Path) -> None:
    assert "no cell has finished" in small.takeover_table(tmp_path)
    assert small.draw_plots(tmp_path, tmp_path / "docs") == []


def test_plots_are_drawn(root: Path, tmp_path: Path) -> None:
    written = small.draw_plots(root, tmp_path / "docs")
    assert [p.name for p in written] == ["small_context_scaling.png",
                                         "small_probe_distance.png"]
    assert all(p.stat().st_size > 10_000 for p in written)

"""The README's results tables are what ``ltbench tables`` renders from results/."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

from ltbench.core.results import append_rows
from ltbench.reporting.tables import MARKER, render

ROOT = Path(__file__).resolve().parents[1]


def test_every_readme_table_equals_what_its_data_renders() -> None:
    text = (ROOT / "README.md").read_text()
    names = {m["name"] for m in MARKER.finditer(text)}
    assert {"verify", "demand", "pilot", "remedy", "costs", "tiny_scaling", "demo"} <= names
    _, changed = render(text, ROOT / "results")
    assert changed == [], f"run `ltbench tables`: {changed} differ from results/"
    for m in MARKER.finditer(text):  # each renders rows of data, not a bare header
        rows = [line for line in m["body"].splitlines()[2:] if line.startswith("| ")]
        assert rows, f"README table {m['name']!r} has no rows: nothing in results/ for it"


def _verify_rows(n: int, failed: int = 0, hook: str = "") -> list[dict[str, object]]:
    return [{"task": "ltbench/Relay-v0", "policy": "expert", "eval_seed": i,
             "success": i >= failed, "score": 1.0, "fired": [hook] if hook else [],
             "recovered": [True] if hook else []} for i in range(n)]


def test_tables_render_from_the_files_and_a_changed_file_is_caught(tmp_path: Path) -> None:
    results = tmp_path / "results"
    append_rows(results / "verify" / "Relay-v0-5hz.csv", _verify_rows(3, failed=1))
    append_rows(results / "verify" / "Relay-v0-5hz-push_gripper.csv",
                _verify_rows(2, hook="push_gripper"))
    (results / "memory_demand").mkdir()
    (results / "memory_demand" / "Relay-v0-language-5hz.json").write_text(json.dumps({
        "episodes": 2, "by_decision": [
            {"stage": "tap_b", "alt_stage": "press_button", "distance": d} for d in (10, 12, 11)]
        + [{"stage": "press_button", "alt_stage": "tap_b", "distance": None}]}))
    readme = "x\n<!-- table:verify -->\nold\n<!-- /table -->\ny\n<!-- table:demand -->\n" \
             "<!-- /table -->\n"
    text, changed = render(readme, results)
    assert changed == ["verify", "demand"]
    assert "| Relay-v0 | language | - | 2/3 | not run | not run |" in text
    assert "| Relay-v0 | language | push_gripper | 2/2, recovered 2/2 | not run |" in text
    assert "| tap_b vs press_button | 3 | 10-12 (median 11) |" in text
    assert "| press_button vs tap_b | 1 | never |" in text
    assert render(text, results) == (text, [])
    append_rows(results / "verify" / "Relay-v0-5hz.csv", _verify_rows(1))
    assert render(text, results)[1] == ["verify"]


def test_a_scaling_table_follows_its_rows_and_probes(tmp_path: Path) -> None:
    shutil.copytree(ROOT / "results" / "demo", tmp_path / "demo")
    readme = "<!-- table:demo -->\n<!-- /table -->\n"
    text, changed = render(readme, tmp_path)
    assert changed == ["demo"] and "| gdn | 64 |" in text and "| expert | - |" in text
    assert render(text, tmp_path) == (text, [])
    # one more episode of GDN at 64, a success, changes its row
    path = tmp_path / "demo" / "results.csv"
    with path.open() as f:
        rows = list(csv.DictReader(f))
    row = next(r for r in rows if r["policy"] == "gdn" and r["context_length"] == "64")
    append_rows(path, [row | {"eval_seed": "999", "success": "1", "score": "1.0",
                              "sha256": "0" * 64}])
    assert render(text, tmp_path)[1] == ["demo"]
    # and a probe file that goes missing drops its accuracy from the table
    shutil.rmtree(tmp_path / "demo" / "probes")
    assert "| gdn | 64 |" in render(text, tmp_path)[0]
    assert render(text, tmp_path)[0].count("| - |") > text.count("| - |")


def test_costs_give_each_cells_cpu_and_wall_time_and_the_runs_total(tmp_path: Path) -> None:
    from ltbench.reporting.tables import costs_table

    folder = tmp_path / "small" / "pupgocar"
    folder.mkdir(parents=True)
    cell = {"status": "ok", "train_cpu_s": 600.0, "probe_cpu_s": 60.0, "eval_cpu_s": 240.0,
            "train_s": 720.0, "probe_s": 60.0, "eval_s": 300.0, "eval_seeds": [1, 1, 2]}
    lines = [{**cell, "cell": "a|L1", "train_cpu_s": 9999.0},  # superseded by its rerun
             {**cell, "cell": "a|L1"}, {**cell, "cell": "b|L1"}, {"cell": "c", "status": "failed"}]
    (folder / "cells.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    table = costs_table(tmp_path).splitlines()
    assert table[2] == ("| small/pupgocar | a L1 | 0.0 | 10.0 | 1.0 | 4.0 (2 seeds, 3 episodes) "
                        "| 15.0 | 18.0 |")
    assert table[-1] == ("| small/pupgocar | **total, 2 cells** (wall: the sum) | | | | | "
                         "30.0 (0.50 core-hours) | 36.0 |")

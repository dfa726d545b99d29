"""The command line, run as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from ltbench.cli.main import main


def ltbench(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "ltbench.cli.main", *args], capture_output=True,
                          text=True, check=check, timeout=300)


def test_list_json_names_tasks_policies_and_presets() -> None:
    doc = json.loads(ltbench("list", "--json").stdout)
    relay = next(t for t in doc["tasks"] if t["id"] == "ltbench/Relay-v0")
    assert relay["hooks"] == ["push_gripper"] and relay["modes"] == ["language"]
    assert relay["configs"] == 1 and relay["splits"] == {"train": 1, "test": 1}
    assert {"expert", "random"} <= set(doc["policies"])
    assert set(doc["presets"]) == {"tiny", "small", "paper"}


def test_rollout_json_prints_one_object_per_episode_and_nothing_else(tmp_path: Path) -> None:
    csv_path = tmp_path / "out.csv"
    out = ltbench("rollout", "--task", "Relay-v0", "--policy", "random", "--seed", "7",
                  "--episodes", "2", "--control-hz", "5", "--json", "--csv", str(csv_path)).stdout
    records = [json.loads(line) for line in out.splitlines()]
    assert [r["seed"] for r in records] == [7, 8]
    for r in records:
        assert {"task", "config", "seed", "score", "success", "stages", "fired", "recovered",
                "steps", "sha256"} <= set(r)
        assert len(r["sha256"]) == 64
    assert csv_path.read_text().count("\n") == 3  # header and two rows


def test_verify_reports_the_expert_and_its_recovery() -> None:
    proc = ltbench("verify", "--task", "ltbench/Relay-v0", "--seeds", "2", "--perturb",
                   "push_gripper", "--json")
    records = [json.loads(line) for line in proc.stdout.splitlines()]
    assert all(r["success"] and r["score"] == 1.0 for r in records)
    assert all(r["fired"][0]["hook"] == "push_gripper" and r["recovered"] == [True]
               for r in records)
    assert "2/2 succeeded" in proc.stderr and "recovered in 2/2" in proc.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["rollout", "--task", "Nope-v0", "--policy", "random"], "unknown task 'Nope-v0'"),
        (["rollout", "--task", "Relay-v0", "--policy", "rnd"], "Did you mean 'random'"),
        (["rollout", "--task", "Relay-v0", "--policy", "random", "--obs-mode", "depth"],
         "unknown obs_mode 'depth'"),
        (["rollout", "--task", "Relay-v0", "--policy", "random", "--mode", "one_shot"],
         "unknown mode 'one_shot' for ltbench/Relay-v0"),
        (["verify", "--task", "Relay-v0", "--perturb", "remove_roof"],
         "unknown perturbation hook 'remove_roof'.*push_gripper"),
        (["verify", "--task", "Relay-v0", "--seeds", "0"], "must be >= 1"),
        (["rollout", "--task", "Relay-v0"], "required: --policy"),
        (["frobnicate"], "invalid choice"),
    ],
)
def test_a_wrong_argument_prints_one_line_and_exits_2(
    args: list[str], message: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(args)
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    import re

    assert re.search(message, err), err


def test_demo_runs_a_context_sweep_and_writes_results_report_and_plots(tmp_path: Path) -> None:
    """``make demo``'s command, shrunk to one training step and one episode a
    cell, 8 demonstrations and 2 probe episodes."""
    from ltbench.core.results import read_rows
    from ltbench.experiments.demo import DEMO_CONTEXTS, DEMO_POLICIES

    out = tmp_path / "demo"
    printed = ltbench("demo", "--out", str(out), "--steps", "1", "--episodes", "1",
                      "--demos", "8", "--probe-episodes", "2",
                      "--cache", str(tmp_path / "cache"), "--no-progress").stdout
    rows = read_rows(out / "results.csv")
    assert {r["policy"] for r in rows} == set(DEMO_POLICIES)
    assert sorted(int(r["context_length"]) for r in rows if r["policy"] == "gdn") == sorted(
        DEMO_CONTEXTS)
    for name in ("context_scaling.png", "probe_scaling.png"):
        png = out / "report" / name
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
        assert str(png) in printed
    assert str(out / "results.csv") in printed and "demo finished in" in printed


def test_soak_cli_reports_finite_state_without_warnings() -> None:
    out = ltbench("soak", "--task", "Relay-v0", "--steps", "300", "--json").stdout
    report = json.loads(out)
    assert report["finite"] and report["warnings"] == {} and report["steps"] == 300


def test_train_then_eval_a_learned_policy_end_to_end(tmp_path: Path) -> None:
    """Collect, train a few steps and evaluate, as a user would (tiny sizes)."""
    from ltbench.data.collect import CollectConfig, collect

    data = collect(CollectConfig(task="Relay-v0", episodes=2, out=str(tmp_path / "data"),
                                 control_hz=5, obs_mode="privileged"))
    ckpt = tmp_path / "ckpt"
    doc = json.loads(ltbench("train", "--policy", "single_step", "--task", "Relay-v0",
                             "--data", data.path, "--steps", "3", "--out", str(ckpt),
                             "--json").stdout)
    assert doc["steps"] == 3 and (ckpt / "model.safetensors").exists()
    out = ltbench("eval", "--checkpoint", str(ckpt), "--task", "Relay-v0", "--episodes", "1",
                  "--json").stdout
    record = json.loads(out)
    assert record["policy"] == "single_step" and record["seed"] == 1_000_000
    assert 1 <= record["steps"] <= 160  # the time limit is 32 s at the checkpoint's 5 Hz
    for command in ("eval", "probe"):  # a Relay policy on another task: refused at once
        wrong = ltbench(command, "--checkpoint", str(ckpt), "--task", "GearBot-v1", check=False)
        assert wrong.returncode == 2 and "Traceback" not in wrong.stderr
        assert "reads 3 object rows" in wrong.stderr and "GearBot-v1 has 9" in wrong.stderr
    # a single-step base with registers, then RoboTTT started from it (the paper's recipe)
    base, robottt = tmp_path / "base", tmp_path / "robottt"
    ltbench("train", "--policy", "single_step", "--registers", "4", "--task", "Relay-v0",
            "--data", data.path, "--steps", "2", "--out", str(base), "--json")
    assert json.loads((base / "config.json").read_text())["model"]["registers"] == 4
    ltbench("train", "--policy", "robottt", "--init", str(base), "--task", "Relay-v0",
            "--context-length", "8", "--data", data.path, "--steps", "2", "--out", str(robottt),
            "--json")
    config = json.loads((robottt / "config.json").read_text())
    assert config["name"] == "robottt" and config["model"]["registers"] == 4


def test_train_on_data_of_another_rate_adopts_it_and_refuses_missing_keys(
        tmp_path: Path) -> None:
    """A 10 Hz dataset under the 5 Hz tiny preset trains a 10 Hz checkpoint, and
    says so; a state-only dataset cannot train the stage oracle."""
    from ltbench.data.collect import CollectConfig, collect

    fast = collect(CollectConfig(task="Relay-v0", episodes=2, out=str(tmp_path / "fast"),
                                 control_hz=10, obs_mode="state"))
    ckpt = tmp_path / "ckpt"
    proc = ltbench("train", "--policy", "single_step", "--task", "Relay-v0", "--data",
                   fast.path, "--steps", "2", "--out", str(ckpt), "--json")
    assert "collected at 10 Hz; training at 10 Hz, not the tiny preset's 5 Hz" in proc.stderr
    assert json.loads((ckpt / "config.json").read_text())["control_hz"] == 10
    oracle = ltbench("train", "--policy", "oracle_stage", "--obs-mode", "privileged", "--task",
                     "Relay-v0", "--data", fast.path, "--steps", "2", "--out",
                     str(tmp_path / "oracle"), check=False)
    assert oracle.returncode == 2 and "Traceback" not in oracle.stderr
    assert "recorded with obs_mode 'state'" in oracle.stderr


def test_rollout_video_writes_the_named_file_or_one_per_episode(tmp_path: Path) -> None:
    ltbench("rollout", "--task", "Relay-v0", "--policy", "expert", "--control-hz", "5",
            "--video", str(tmp_path / "out.mp4"))
    assert (tmp_path / "out.mp4").stat().st_size > 1000
    assert [p.name for p in tmp_path.iterdir()] == ["out.mp4"]  # no recording folder left
    ltbench("rollout", "--task", "Relay-v0", "--policy", "random", "--control-hz", "5",
            "--episodes", "2", "--video", str(tmp_path / "many"))
    assert sorted(p.name for p in (tmp_path / "many").iterdir()) == [
        "random-episode-0.mp4", "random-episode-1.mp4"]
    done = ltbench("rollout", "--task", "Relay-v0", "--policy", "expert", "--control-hz", "5",
                   "--episodes", "2", "--video", str(tmp_path / "two.mp4"))
    written = [tmp_path / "two-0.mp4", tmp_path / "two-1.mp4"]
    assert all(p.stat().st_size > 1000 for p in written)
    assert f"video: {written[0]}, {written[1]}" in done.stderr  # says where each went


def test_version_and_help_read_as_plain_text() -> None:
    import ltbench as package

    assert ltbench("--version").stdout.strip() == f"ltbench {package.__version__}"
    assert "`" not in ltbench("--help").stdout

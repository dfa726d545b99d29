"""``ltbench report``: grouping, intervals, files, plots and bad input."""

from __future__ import annotations

import argparse
import csv
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ltbench.cli.report import register_report
from ltbench.core.results import COLUMNS, append_rows
from ltbench.core.stats import bootstrap_interval, proportion_interval
from ltbench.reporting.report import (
    Episode,
    GroupKey,
    ResultsError,
    detect_preset,
    load_episodes,
    make_report,
)

TASK = "ltbench/Relay-v0"


def _rows(policy: str, scores: list[float], *, context_length: int = 1,
          train_seeds: int | None = None, task: str = TASK, perturbation: str = "",
          fired: list[bool] | None = None, recovered: list[bool] | None = None,
          ) -> Iterator[dict[str, Any]]:
    """One row per score; training seeds cycle when ``train_seeds`` is given."""
    for i, score in enumerate(scores):
        hit = bool(fired and fired[i])
        yield {
            "task": task, "config": i % 4, "split": "test", "mode": "language",
            "perturbation": perturbation, "policy": policy, "context_length": context_length,
            "train_seed": "" if train_seeds is None else i % train_seeds,
            "eval_seed": 1_000_000 + i, "score": score, "success": score == 1.0,
            "stages": ["a"], "steps": 100, "wall_s": 0.1, "latency_ms_mean": 1.0,
            "latency_ms_p95": 2.0, "fired": ["drop"] if hit else [],
            "recovered": [bool(recovered and recovered[i])] if hit else [],
            "sha256": "0" * 8,
        }


@pytest.fixture(scope="module")
def results_csv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("results") / "results.csv"
    rng = np.random.default_rng(0)
    append_rows(path, _rows("random", [0.0] * 8))
    append_rows(path, _rows("single_step", [0.0, 1.0, 1.0, 0.5], train_seeds=1))
    append_rows(path, _rows("expert", [1.0] * 8))
    for length, level in ((4, 0.3), (16, 0.5), (64, 0.8)):
        scores = np.clip(rng.normal(level, 0.1, size=12), 0, 1).round(3).tolist()
        append_rows(path, _rows("robottt", scores, context_length=length, train_seeds=3))
    append_rows(path, _rows("expert", [1.0, 0.5, 1.0, 1.0], perturbation="drop",
                            fired=[True, True, True, False], recovered=[True, False, True, False]))
    append_rows(path, _rows("expert", [1.0] * 4, task="ltbench/Circuit-v0"))
    return path


@pytest.fixture(scope="module")
def tiny_report(results_csv: Path, tmp_path_factory: pytest.TempPathFactory) -> Any:
    return make_report([results_csv], tmp_path_factory.mktemp("out"), preset="tiny",
                       n_resamples=2000)


def _group(report: Any, policy: str, context_length: int = 1,
           perturbation: str = "", task: str = TASK) -> Any:
    key = GroupKey(task, "test", "language", perturbation, policy, context_length)
    [summary] = [s for s in report.summaries if s.key == key]
    return summary


def test_report_writes_markdown_summary_and_plots(tiny_report: Any) -> None:
    files = tiny_report.files
    for name in ("context_scaling", "task_bars"):
        png, svg = files[f"{name}_png"].read_bytes(), files[f"{name}_svg"].read_text()
        assert png.startswith(b"\x89PNG") and len(png) > 10_000
        assert "<svg" in svg and "mean score (95% CI)" in svg
    with files["summary"].open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(tiny_report.summaries) == 8
    robottt = [r for r in rows if r["policy"] == "robottt"]
    assert [int(r["context_length"]) for r in robottt] == [4, 16, 64]
    assert all(int(r["episodes"]) == 12 and int(r["train_seeds"]) == 3 for r in robottt)
    text = files["report"].read_text()
    assert "| ltbench/Relay-v0 | test | language | — | — | single_step | 1 | 4 | 1 | " in text
    assert "smoke test (tiny preset)" in text
    assert "fewer than 3 training seeds" in text


def test_group_numbers_match_a_hand_computation(tiny_report: Any) -> None:
    s = _group(tiny_report, "single_step")
    # scores [0, 1, 1, 0.5]: mean 0.625, full successes 2/4; the exact
    # bootstrap percentiles are 0.25 and 1.0 (tests/test_stats.py enumerates)
    assert (s.score.mean, s.successes, s.episodes, s.train_seeds) == (0.625, 2, 4, 1)
    assert (s.score.low, s.score.high) == pytest.approx((0.25, 1.0))
    assert s.success == pytest.approx(proportion_interval(2, 4))
    assert s.recovery is None and s.fired == 0

    r = _group(tiny_report, "robottt", 16)
    with tiny_report.files["summary"].open() as f:
        row = next(x for x in csv.DictReader(f)
                   if x["policy"] == "robottt" and x["context_length"] == "16")
    assert [float(row[c]) for c in ("score_mean", "score_low", "score_high")] == list(r.score[:3])
    assert r.score.low < r.score.mean < r.score.high


def test_hierarchical_interval_uses_the_training_seeds(results_csv: Path) -> None:
    episodes, _ = load_episodes([results_csv])
    group = [e for e in episodes if e.key.policy == "robottt" and e.key.context_length == 64]
    scores, seeds = [e.score for e in group], [e.train_seed for e in group]
    assert sorted(set(seeds)) == ["0", "1", "2"]
    expected = bootstrap_interval(scores, groups=seeds, n_resamples=500, seed=3)
    report = make_report([results_csv], results_csv.parent / "seeded", n_resamples=500, seed=3)
    assert _group(report, "robottt", 64).score == expected


def test_recovery_counts_only_episodes_where_a_perturbation_fired(tiny_report: Any) -> None:
    s = _group(tiny_report, "expert", perturbation="drop")
    assert (s.episodes, s.fired, s.recovered, s.successes) == (4, 3, 2, 3)
    assert s.recovery == pytest.approx(proportion_interval(2, 3))
    assert "2/3 " in tiny_report.files["report"].read_text()


def test_all_equal_scores_give_a_zero_width_interval_in_the_report(tiny_report: Any) -> None:
    for policy, value in (("random", 0.0), ("expert", 1.0)):
        s = _group(tiny_report, policy)
        assert s.score.low == s.score.mean == s.score.high == value
    with tiny_report.files["summary"].open() as f:
        assert "nan" not in f.read().lower()


def test_context_scaling_plot_has_a_log2_axis_and_reference_lines(tiny_report: Any) -> None:
    fig = tiny_report.figures["context_scaling"]
    # only conditions with a curve get a panel (Circuit and the perturbed run have none)
    [relay] = [ax for ax in fig.axes if ax.get_visible()]
    assert relay.get_title() == f"{TASK} · test configs · language"
    assert relay.get_xscale() == "log" and relay.xaxis.get_transform().base == 2
    labels = {t.get_text() for t in relay.get_legend().get_texts()}
    assert {"chance (random)", "memoryless (single_step)", "expert", "robottt"} <= labels
    flat = {line.get_label(): set(line.get_ydata()) for line in relay.get_lines()}
    assert flat["chance (random)"] == {0.0} and flat["expert"] == {1.0}
    assert [t.get_text() for t in relay.get_xticklabels()] == ["4", "16", "64"]


def test_tiny_preset_is_labelled_in_every_plot_title(tiny_report: Any, results_csv: Path,
                                                     tmp_path: Path) -> None:
    for name, fig in tiny_report.figures.items():
        assert "smoke test (tiny preset)" in fig.get_suptitle()
        assert "smoke test (tiny preset)" in tiny_report.files[f"{name}_svg"].read_text()
    plain = make_report([results_csv], tmp_path, n_resamples=200)
    assert plain.preset is None
    assert all("smoke test" not in f.get_suptitle() for f in plain.figures.values())
    assert "smoke test" not in (tmp_path / "context_scaling.svg").read_text()


def test_reference_only_results_still_plot_and_say_so(tmp_path: Path) -> None:
    path = tmp_path / "results.csv"
    append_rows(path, _rows("expert", [1.0, 0.5]))
    append_rows(path, _rows("random", [0.0, 0.0]))
    report = make_report([path], tmp_path / "out", n_resamples=100)
    title = report.figures["context_scaling"].get_suptitle()
    assert title == "Context scaling (no policy beyond the reference policies)"
    assert (tmp_path / "out" / "context_scaling.png").stat().st_size > 0


def test_preset_comes_from_a_preset_column_and_must_agree_with_the_flag() -> None:
    key = GroupKey(TASK, "", "language", "", "expert", 1)
    tiny = [Episode(key, "", 1.0, True, False, False, preset="tiny")]
    assert detect_preset(tiny) == "tiny" and detect_preset(tiny, "tiny") == "tiny"
    assert detect_preset([Episode(key, "", 1.0, True, False, False)], "small") == "small"
    with pytest.raises(ResultsError, match="--preset small but the rows say preset tiny"):
        detect_preset(tiny, "small")


def test_rows_repeated_across_files_count_once(results_csv: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy.csv"
    copy.write_text(results_csv.read_text())
    once, _ = load_episodes([results_csv])
    twice, notes = load_episodes([results_csv, copy])
    assert len(twice) == len(once) and notes == [f"{len(once)} duplicate rows (same episode "
                                                 "key) counted once"]


def _cli(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="ltbench")
    register_report(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(argv)


def test_cli_report_prints_one_json_document(results_csv: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    args = _cli(["report", str(results_csv), "--out", str(tmp_path), "--json",
                 "--resamples", "300", "--preset", "tiny"])
    assert args.func(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["preset"] == "tiny" and len(doc["groups"]) == 8
    assert Path(doc["files"]["context_scaling_svg"]).is_file()
    single = next(g for g in doc["groups"] if g["policy"] == "single_step")
    assert single["score_mean"] == 0.625 and single["successes"] == 2


def test_cli_rejects_a_bad_confidence_or_preset(capsys: pytest.CaptureFixture[str]) -> None:
    for flag in (["--confidence", "1.5"], ["--preset", "huge"]):
        with pytest.raises(SystemExit):
            _cli(["report", "r.csv", "--out", "o", *flag])
    assert "must be in (0, 1)" in capsys.readouterr().err


def _header_only(path: Path) -> Path:
    path.write_text(",".join(COLUMNS) + "\n")
    return path


def _bad_score(path: Path) -> Path:
    append_rows(path, _rows("expert", [1.0]))
    path.write_text(path.read_text().replace(",1.0,1,", ",high,1,"))
    return path


@pytest.mark.parametrize(("make", "match"), [
    (lambda p: p, r"results file .*missing\.csv does not exist"),
    (lambda p: (p.write_text(""), p)[1], "is empty"),
    (_header_only, "no episodes in .* \\(header only\\)"),
    (lambda p: (p.write_text("a,b\n1,2\n"), p)[1], "not an ltbench results CSV: missing"),
    (_bad_score, "line 2: score 'high'"),
])
def test_bad_results_files_raise_a_clear_error(make: Any, match: str, tmp_path: Path) -> None:
    path = make(tmp_path / "missing.csv")
    with pytest.raises(ResultsError, match=match):
        make_report([path], tmp_path / "out", n_resamples=100)
    assert not (tmp_path / "out" / "report.md").exists()


def test_no_results_files_raise() -> None:
    with pytest.raises(ResultsError, match="no results files given"):
        load_episodes([])


def test_rollouts_at_other_rates_and_observation_modes_are_grouped_apart(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from ltbench.cli import main as cli

    csv_path = tmp_path / "mixed.csv"
    base = ["rollout", "--task", "Relay-v0", "--policy", "random", "--json", "--csv",
            str(csv_path)]
    assert cli.main([*base, "--episodes", "3", "--control-hz", "5"]) == 0
    assert cli.main([*base, "--episodes", "3", "--control-hz", "30"]) == 0
    assert cli.main([*base, "--episodes", "1", "--control-hz", "10",
                     "--obs-mode", "privileged"]) == 0
    capsys.readouterr()
    report = make_report([csv_path], tmp_path / "out", n_resamples=100)
    groups = {s.key.setting: s.episodes for s in report.summaries}
    assert groups == {"5 Hz · state": 3, "30 Hz · state": 3, "10 Hz · privileged": 1}
    assert report.notes == []  # nothing dropped: the same seeds, three settings

    copy = tmp_path / "again.csv"
    copy.write_text(csv_path.read_text())
    args = _cli(["report", str(csv_path), str(copy), "--out", str(tmp_path / "twice"),
                 "--resamples", "100"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "note: 7 duplicate rows (same episode key) counted once" in out
    assert out.count("success 0/3") == 2 and out.count("success 0/1") == 1

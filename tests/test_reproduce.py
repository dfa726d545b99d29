"""ltbench reproduce: each experiment, shrunk, writes results, a report, plots and
the paper's numbers beside ours; the paper's numbers cite their lines."""

from __future__ import annotations

import json
import re
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from ltbench.core.errors import ConfigError
from ltbench.core.results import read_rows
from ltbench.experiments.reproduce import (
    EXPERIMENTS,
    PAPER_NUMBERS,
    Overrides,
    base_variants,
    compare,
    paper_numbers,
    reproduce,
)

ROOT = Path(__file__).resolve().parents[1]
TEX = ROOT.parent / "shared" / "paper" / "robottt.tex"
SHRUNK = Overrides(steps=1, episodes=1, demo_episodes=2, context_lengths=(4,),
                   probe_episodes=2, dagger_episodes=1)


@pytest.fixture(scope="session")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.getbasetemp() / "ltbench-cache"
    path.mkdir(exist_ok=True)
    return path


def test_paper_numbers_cite_lines_that_hold_them() -> None:
    doc = paper_numbers()
    assert set(doc["experiments"]) == set(EXPERIMENTS)
    if not TEX.exists():
        pytest.skip(f"{TEX} is not here")
    lines = TEX.read_text().splitlines()
    for experiment, entries in doc["experiments"].items():
        assert entries, experiment
        for e in entries:
            text = lines[e["line"] - 1]
            if "score" in e:
                assert re.search(rf"\b{e['score'] * 100:g}\\%", text), (experiment, e)
            elif "relative" in e:
                assert f"{abs(e['relative']) * 100:g}\\%" in text, (experiment, e)
            else:
                assert re.search(rf"\b{e['k']} / {e['n']}\b", text), (experiment, e)
    assert json.loads(PAPER_NUMBERS.read_text()) == doc


def test_reproduce_scaling_at_a_shrunk_tiny_writes_results_report_and_plot(
        tmp_path: Path, cache: Path) -> None:
    out = tmp_path / "scaling"
    result = reproduce("scaling", "tiny", out, overrides=replace(SHRUNK, probe=False),
                       cache=str(cache), progress=False)
    assert not result.failed
    rows = read_rows(out / "results.csv")
    assert Counter(r["policy"] for r in rows) == {
        p: 1 for p in ("robottt", "gdn", "single_step+registers", "single_step", "history",
                       "oracle_stage", "expert", "random")}
    assert {r["task"] for r in rows} == {"ltbench/Relay-v0"}
    assert all(int(r["eval_seed"]) >= 1_000_000 for r in rows)
    assert {r["context_length"] for r in rows if r["policy"] in ("robottt", "gdn")} == {"4"}
    for name in ("context_scaling_png", "context_scaling_svg", "task_bars_png", "report",
                 "summary", "comparison"):
        assert result.files[name].stat().st_size > 0, name
    assert "smoke test (tiny preset)" in result.files["context_scaling_svg"].read_text()
    comparison = result.files["comparison"].read_text()
    assert "| 328 |" in comparison and "Differences from the paper" in comparison
    robottt = next(c for c in compare("main", result_summaries(out), "tiny")
                   if c.policy == "robottt" and c.what == "mean score")
    assert robottt.ours != "not run" and "Relay-v0" in robottt.where
    # a paper task we did not run: Relay stands in at tiny, and says so; else not run
    for preset_name, stands_in in (("tiny", True), ("small", False)):
        rows = [c for c in compare("main", result_summaries(out), preset_name)
                if c.task == "PupGoCar-v0" and c.policy == "single_step"]
        assert rows
        for c in rows:
            if stands_in:
                assert c.ours != "not run" and "standing in for PupGoCar-v0" in c.where
            else:
                assert (c.ours, c.where) == ("not run", "")


def test_robottt_starts_from_a_single_step_base_and_is_still_post_trained() -> None:
    from ltbench.core.presets import preset
    from ltbench.experiments.sweep.spec import SweepSpec

    for name in ("tiny", "small"):
        p = preset(name)
        variants = base_variants(name)
        spec = SweepSpec(policies=("robottt", "single_step+registers"), tasks=("Relay-v0",),
                         preset=name, variants=variants,
                         post_training_context=None if name == "tiny" else
                         p.post_training_context)
        t = spec.training(spec.variant("robottt"), "Relay-v0", 16, 0)
        if name == "small":  # pretrained at 16 from the base, then post-trained at 64
            assert t.context_length == p.post_training_context and t.init is not None
            t = t.init
        assert t.context_length == 16 and t.policy == "robottt"
        assert t.init is not None and t.init.policy == "single_step"
        assert t.init.context_length == 1
        assert dict(dict(t.init.options)["model"]) == {"registers": p.registers}


def test_tiny_experiments_train_the_reproduce_plan_unless_steps_are_given(
        tmp_path: Path) -> None:
    from ltbench.experiments.reproduce import REPRODUCE_STEPS, Setup
    from ltbench.learning.pipeline import PLANS

    def setup(preset_name: str, overrides: Overrides) -> Setup:
        return Setup("scaling", preset_name, None, overrides, run=lambda spec: None,
                     cache=tmp_path)

    def steps(spec: Any) -> set[int]:
        return {c.training.steps for c in spec.cells() if c.training is not None}

    policies, variants = ["robottt", "gdn", "single_step+registers"], base_variants("tiny")
    tiny = setup("tiny", Overrides()).spec(policies, ["Relay-v0"], variants=variants)
    assert steps(tiny) == {REPRODUCE_STEPS["tiny"]} != {PLANS["tiny"].steps}
    given = setup("tiny", Overrides(steps=7)).spec(policies, ["Relay-v0"], variants=variants)
    assert steps(given) == {7}
    small = setup("small", Overrides()).spec(["gdn"], ["Relay-v0"])
    assert steps(small) == {PLANS["small"].steps}


def test_the_shipped_tiny_scaling_sweep_is_the_reproduce_experiment(tmp_path: Path) -> None:
    from ltbench.experiments.reproduce import BUILDERS, Setup
    from ltbench.experiments.sweep.spec import load_config, spec_from_mapping

    shipped, _ = spec_from_mapping(load_config(ROOT / "sweeps" / "tiny_scaling.toml"))
    specs: list[Any] = []
    BUILDERS["scaling"](Setup("scaling", "tiny", None, Overrides(), run=specs.append,
                              cache=tmp_path))
    (experiment,) = specs

    def trainings(spec: Any) -> list[str]:
        return sorted(c.training.key() for c in spec.cells() if c.training is not None)

    assert sorted(c.cell_id for c in shipped.cells()) == sorted(
        c.cell_id for c in experiment.cells())
    assert trainings(shipped) == trainings(experiment)


def test_policies_narrow_an_experiment_and_unknown_ones_are_said(tmp_path: Path,
                                                                  cache: Path) -> None:
    result = reproduce("scaling", "tiny", tmp_path / "narrow", cache=str(cache), progress=False,
                       overrides=replace(SHRUNK, probe=False,
                                         policies=("single_step", "random", "sarsa")))
    rows = read_rows(tmp_path / "narrow" / "results.csv")
    assert Counter(r["policy"] for r in rows) == {"single_step": 1, "random": 1}
    # a kept policy's base comes along: RoboTTT starts from single_step+registers
    reproduce("scaling", "tiny", tmp_path / "base", cache=str(cache), progress=False,
              overrides=replace(SHRUNK, probe=False, policies=("robottt",)))
    rows = read_rows(tmp_path / "base" / "results.csv")
    assert Counter(r["policy"] for r in rows) == {"robottt": 1, "single_step+registers": 1}
    assert any("sarsa" in gap for gap in result.gaps)
    with pytest.raises(ConfigError, match="none of the policies"):
        reproduce("scaling", "tiny", tmp_path / "none", cache=str(cache), progress=False,
                  overrides=replace(SHRUNK, probe=False, policies=("sarsa",)))


def result_summaries(out: Path) -> list[Any]:
    from ltbench.reporting.report import load_episodes, summarise

    episodes, _ = load_episodes([out / "results.csv"])
    return summarise(episodes, n_resamples=200)


@pytest.mark.parametrize("experiment", ["ablations", "dagger", "perturbation", "one_shot"])
def test_every_other_experiment_runs_at_a_shrunk_tiny(experiment: str, tmp_path: Path,
                                                      cache: Path) -> None:
    out = tmp_path / experiment
    result = reproduce(experiment, "tiny", out, overrides=SHRUNK, cache=str(cache),
                       progress=False)
    assert not result.failed
    rows = read_rows(out / "results.csv")
    assert rows and result.files["report"].stat().st_size > 0
    assert result.gaps, "every experiment says how it differs from the paper's"
    policies = {r["policy"] for r in rows}
    if experiment == "ablations":
        assert {"robottt", "single_step"} <= policies
        probes = [json.loads(p.read_text()) for p in (out / "probes").glob("robottt-*.json")]
        assert probes and all("error" not in p for p in probes), probes
        assert "aliased-decision accuracy" in result.files["comparison"].read_text()
        assert result.files["probe_scaling_png"].stat().st_size > 0
    elif experiment == "dagger":
        assert {"robottt", "robottt+full_trajectories", "single_step+full_trajectories"} \
            <= policies
    elif experiment == "perturbation":
        assert {r["perturbation"] for r in rows} == {"push_gripper"}
    else:
        assert {(r["task"], r["mode"], r["split"]) for r in rows} == {
            ("ltbench/Circuit-v0", "one_shot", "test")}


def test_dry_run_lists_the_experiments_cells_and_runs_nothing(tmp_path: Path) -> None:
    from ltbench.experiments.reproduce import reproduce_dry_run

    doc = reproduce_dry_run("scaling", "tiny", tmp_path / "out", cache=str(tmp_path / "c"))
    labels = {c["cell"].split("|")[0] for c in doc["cells"]}
    assert {"robottt", "gdn", "single_step", "oracle_stage", "expert", "random"} <= labels
    assert len(doc["cells"]) == 12 and doc["unmeasured"] == 12
    assert not (tmp_path / "out").exists() and not (tmp_path / "c").exists()

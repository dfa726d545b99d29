"""ltbench sweep: cells, the checkpoint cache, resume after SIGKILL, local vs Ray."""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from ltbench.cli.sweep import register_sweep, spec_from_args
from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.results import read_rows
from ltbench.experiments.sweep.cache import ensure_data, ensure_trained
from ltbench.experiments.sweep.jobs import run_probe
from ltbench.experiments.sweep.run import check_folder_spec, run_sweep
from ltbench.experiments.sweep.spec import (
    DataSpec,
    SweepSpec,
    Variant,
    load_config,
    resume_key,
    spec_from_mapping,
)

TIMING = ("wall_s", "latency_ms_mean", "latency_ms_p95")
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="session")
def cache(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One checkpoint and dataset cache for the session (shared by the test files)."""
    path = tmp_path_factory.getbasetemp() / "ltbench-cache"
    path.mkdir(exist_ok=True)
    return path


def _keys(rows: list[dict[str, str]]) -> Counter[tuple[str, ...]]:
    return Counter(resume_key(r) for r in rows)


# ------------------------------------------------------------------ cells
def test_cells_sweep_sequence_policies_over_contexts_and_train_only_learned_ones() -> None:
    spec = SweepSpec(policies=("robottt", "single_step", "history", "random"),
                     context_lengths=(4, 16), train_seeds=(0, 1), episodes=3)
    cells = spec.cells()
    by = Counter(c.label for c in cells)
    assert by == {"robottt": 4, "single_step": 2, "history": 2, "random": 1}
    assert {c.context_length for c in cells if c.label == "history"} == {5}
    random = next(c for c in cells if c.label == "random")
    assert random.training is None and random.train_seed is None
    assert all(c.eval_seeds == (1_000_000, 1_000_001, 1_000_002) for c in cells)
    assert {c.obs_mode for c in SweepSpec(policies=("oracle_stage",)).cells()} == {"privileged"}
    # every cell of the tiny preset: Relay at 5 Hz, 20 episodes by default
    assert all(c.control_hz == 5 and len(c.eval_seeds) == 20 for c in
               SweepSpec(policies=("expert",)).cells())


def test_bad_specs_name_the_field_and_the_valid_values(tmp_path: Path) -> None:
    with pytest.raises(UnknownNameError, match="robotttt"):
        SweepSpec(policies=("robotttt",))
    with pytest.raises(UnknownNameError, match="push_gripper"):
        SweepSpec(policies=("random",), perturbations=("remove_roof",))
    with pytest.raises(ConfigError, match="evaluation seeds start at 1000000"):
        SweepSpec(policies=("random",), eval_seed=5)
    with pytest.raises(ConfigError, match="context_lengths"):
        SweepSpec(policies=("robottt",), context_lengths=(0,))
    with pytest.raises(ConfigError, match=r"unknown sweep keys.*'polices'"):
        spec_from_mapping({"polices": ["random"]})
    with pytest.raises(ConfigError, match="not trained"):
        SweepSpec(policies=("x",), variants={"x": Variant("x", "random", model={"d": 1})})


def test_toml_config_and_flags_give_one_spec(tmp_path: Path) -> None:
    config = tmp_path / "sweep.toml"
    config.write_text('preset = "tiny"\npolicies = ["robottt", "expert"]\n'
                      'perturbations = ["none", "push_gripper"]\ncontext_lengths = [4, 16]\n'
                      'episodes = 3\nworkers = 1\n'
                      '[variants.linear]\npolicy = "robottt"\n'
                      'model = { temporal = "ttt-linear-all" }\n')
    parser = argparse.ArgumentParser()
    register_sweep(parser.add_subparsers())
    args = parser.parse_args(["sweep", str(config), "--context-lengths", "64",
                              "--out", str(tmp_path / "o"), "--backend", "ray"])
    spec, run = spec_from_args(args)
    assert spec.context_lengths == (64,) and spec.perturbations == ("", "push_gripper")
    assert spec.variants["linear"].model == {"temporal": "ttt-linear-all"}
    assert (run.backend, run.workers, run.out) == ("ray", 1, str(tmp_path / "o"))
    assert load_config(config)["episodes"] == 3
    for example in sorted((ROOT / "sweeps").glob("*.toml")):
        spec, _ = spec_from_mapping(load_config(example))
        assert spec.cells(), example


# ------------------------------------------------------------------ cache
def test_cache_key_changes_with_every_input_and_reuses_otherwise(cache: Path) -> None:
    spec = SweepSpec(policies=("single_step", "robottt"), steps=2,
                     data=DataSpec(episodes=3))
    v = spec.variant("single_step")
    base = spec.training(v, "ltbench/Relay-v0", 1, 0)
    assert base.key() == spec.training(v, "ltbench/Relay-v0", 1, 0).key()
    assert base.key() == SweepSpec(policies=("single_step",), steps=2, episodes=7,
                                   data=DataSpec(episodes=3)).training(
        v, "ltbench/Relay-v0", 1, 0).key(), "evaluation settings must not change the key"
    changed = {
        "policy": spec.training(spec.variant("robottt"), "ltbench/Relay-v0", 1, 0),
        "task": spec.training(v, "ltbench/Circuit-v0", 1, 0),
        "preset": replace(spec, preset="small").training(v, "ltbench/Relay-v0", 1, 0),
        "context length": replace(base, context_length=16),
        "train seed": spec.training(v, "ltbench/Relay-v0", 1, 1),
        "obs mode": replace(base, obs_mode="privileged"),
        "steps": replace(spec, steps=3).training(v, "ltbench/Relay-v0", 1, 0),
        "code version": replace(base, code_version="0.0.0+other"),
        "data": replace(base, data=DataSpec(episodes=4)),
        "options": spec.training(Variant("r", "single_step", model={"registers": 4}),
                                 "ltbench/Relay-v0", 1, 0),
    }
    keys = {name: t.key() for name, t in changed.items()}
    assert base.key() not in keys.values()
    assert len(set(keys.values())) == len(keys), keys

    folder, trained = ensure_trained(base, cache / "checkpoints")
    assert trained and (folder / "model.safetensors").exists()
    stamp = (folder / "model.safetensors").stat().st_mtime_ns
    again, trained_again = ensure_trained(spec.training(v, "ltbench/Relay-v0", 1, 0),
                                          cache / "checkpoints")
    assert (again, trained_again) == (folder, False)
    assert (folder / "model.safetensors").stat().st_mtime_ns == stamp
    marker = json.loads((folder / "sweep_training.json").read_text())
    assert marker["key"] == base.key() and marker["steps"] == 2


def test_dagger_data_is_driven_by_the_named_variant_and_keyed_by_its_training(
        cache: Path) -> None:
    from ltbench.data.datasets import iterate_raw, read_metadata

    data = DataSpec(kind="dagger", driver="single_step", episodes=3, rollouts=2)
    spec = SweepSpec(policies=("single_step", "pooled"), steps=2, data=DataSpec(episodes=3),
                     variants={"pooled": Variant("pooled", "single_step", data=data)})
    driver = spec.training(spec.variant("single_step"), "ltbench/Relay-v0", 1, 0)
    pooled = spec.training(spec.variant("pooled"), "ltbench/Relay-v0", 1, 0)
    assert pooled.driver == driver and pooled.identity()["driver"] == driver.key()
    other = replace(spec, steps=3).training(spec.variant("pooled"), "ltbench/Relay-v0", 1, 0)
    assert other.driver is not None and other.driver.key() != driver.key()
    assert other.key() != pooled.key(), "a retrained driver must make another pool"
    assert "driver" not in driver.identity(), "keys of trainings without a driver stay as they were"

    folder, trained = ensure_trained(pooled, cache / "checkpoints")
    assert trained and (cache / "checkpoints" / driver.dirname / "sweep_training.json").exists()
    pool = ensure_data(pooled, cache / "datasets")
    meta = read_metadata(pool)
    assert meta["kind"] == "mixed" and "single_step" in meta["policy"]
    kinds = Counter(str(m["kind"]) for _, m in iterate_raw(pool))
    assert kinds == Counter({"expert": 3, "dagger": 2}), kinds
    assert all(int(m["seed"]) >= 500_000 for _, m in iterate_raw(pool) if m["kind"] == "dagger")
    assert ensure_trained(pooled, cache / "checkpoints") == (folder, False)


def test_dagger_data_needs_a_trained_driver_of_the_sweep() -> None:
    with pytest.raises(ConfigError, match="needs a `driver`"):
        DataSpec(kind="dagger")
    with pytest.raises(ConfigError, match="`rollouts` goes with"):
        DataSpec(rollouts=4)
    for driver in ("gdn", "expert", "pooled"):
        with pytest.raises(ConfigError, match=f"driven by '{driver}'"):
            SweepSpec(policies=("single_step", "expert", "pooled"), variants={
                "pooled": Variant("pooled", "single_step",
                                  data=DataSpec(kind="dagger", driver=driver))})


# ---------------------------------------------------------- resume, orphans
def _children(pid: int) -> list[int]:
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def _rows_on_disk(path: Path) -> int:
    return max(0, path.read_bytes().count(b"\n") - 1) if path.exists() else 0


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigkilled_sweep_leaves_no_orphan_and_resumes_exactly_once(tmp_path: Path,
                                                                    cache: Path) -> None:
    out = tmp_path / "sweep"
    results = out / "results.csv"
    argv = ["--policies", "random,expert", "--episodes", "16", "--out", str(out),
            "--workers", "2", "--cache", str(cache), "--no-progress"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.Popen([sys.executable, "-m", "ltbench.cli", "sweep", *argv], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    while _rows_on_disk(results) < 6 and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.05)
    workers = _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert _rows_on_disk(results) < 32, "the sweep finished before the kill"
    assert workers, "the sweep ran no worker processes"
    time.sleep(1.5)
    assert not [w for w in workers if _alive(w)], "a worker outlived its killed parent"
    before = results.read_bytes()
    time.sleep(1.5)
    assert results.read_bytes() == before, "something kept writing after the kill"

    spec = SweepSpec(policies=("random", "expert"), episodes=16)
    result = run_sweep(spec, out, workers=2, cache=str(cache), progress=False)
    assert not result.failed and result.episodes == 32 - len(read_rows_bytes(before))
    after = results.read_bytes()
    assert after.startswith(before), "rows written before the kill changed"
    keys = _keys(read_rows(results))
    expected = {resume_key(c.row_identity(s)) for c in spec.cells() for s in c.eval_seeds}
    assert set(keys) == expected and set(keys.values()) == {1}

    rerun = run_sweep(spec, out, workers=2, cache=str(cache), progress=False)
    assert (rerun.episodes, rerun.skipped) == (0, 2)
    assert results.read_bytes() == after


def read_rows_bytes(data: bytes) -> list[dict[str, str]]:
    text = data.decode()
    return list(csv.DictReader(text[: text.rfind("\n") + 1].splitlines()))


# -------------------------------------------------------------- local vs Ray
@pytest.fixture()
def local_ray() -> object:
    """A Ray instance on loopback, started and stopped here."""
    ray = pytest.importorskip("ray")
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    ray.init(num_cpus=2, _node_ip_address="127.0.0.1", include_dashboard=False,
             log_to_driver=False)
    yield ray
    ray.shutdown()


def _comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    return sorted(({k: v for k, v in r.items() if k not in TIMING} for r in rows),
                  key=resume_key)


def test_local_and_ray_backends_give_the_same_rows(tmp_path: Path, cache: Path,
                                                   local_ray: object) -> None:
    spec = SweepSpec(policies=("random", "expert", "single_step"), episodes=2, steps=2,
                     data=DataSpec(episodes=3))
    local = run_sweep(spec, tmp_path / "local", workers=2, cache=str(cache), progress=False)
    ray_run = run_sweep(spec, tmp_path / "ray", backend="ray", cache=str(cache),
                        progress=False)
    assert not local.failed and not ray_run.failed
    a, b = read_rows(local.results), read_rows(ray_run.results)
    assert len(a) == 6 and _comparable(a) == _comparable(b)

    records = [json.loads(line) for line in (tmp_path / "ray" / "cells.jsonl").open()]
    local_pids = {json.loads(line)["pid"] for line in (tmp_path / "local" / "cells.jsonl").open()}
    assert len(records) == 3
    for r in records:
        assert r["backend"] == "ray" and r["ray_worker_process"] is True, r
        assert r["ray_worker_id"] and r["pid"] != os.getpid() and r["pid"] not in local_pids
    ran = {(r["policy"], s) for r in records for s in r["eval_seeds"]}
    assert ran == {(row["policy"], int(row["eval_seed"])) for row in b}


def test_a_failing_cell_is_recorded_and_the_sweep_goes_on(tmp_path: Path, cache: Path) -> None:
    spec = SweepSpec(policies=("random", "bad"), episodes=2,
                     variants={"bad": Variant("bad", "expert", eval_options={"noise": -1.0})})
    result = run_sweep(spec, tmp_path, workers=1, cache=str(cache), progress=False)
    assert len(result.failed) == 1 and "noise must be >= 0" in result.failed[0]
    assert {r["policy"] for r in read_rows(result.results)} == {"random"}
    records = {json.loads(line)["policy"]: json.loads(line)
               for line in (tmp_path / "cells.jsonl").open()}
    assert records["bad"]["status"] == "error" and records["random"]["status"] == "ok"


# ------------------------------------------------------------------ probes
def fake_probe(task: str, *, checkpoint: str, seed: int, train_seed: int) -> dict[str, object]:
    """A probe entry that declares a few of the offered arguments."""
    return {"task": task, "checkpoint": checkpoint, "seed": seed, "train_seed": train_seed}


def test_the_probe_seam_passes_the_arguments_the_entry_declares(tmp_path: Path) -> None:
    spec = SweepSpec(policies=("robottt",), context_lengths=(16,), train_seeds=(2,))
    cell = spec.cells()[0]
    assert cell.training is not None
    doc = run_probe(cell, tmp_path, cell.training, entry=f"{__name__}:fake_probe")
    assert doc == {"task": "ltbench/Relay-v0", "checkpoint": str(tmp_path),
                   "seed": 1_000_000, "train_seed": 2}


# ---------------------------------------------------- takeovers, costs, dry run
def test_small_contexts_are_capped_at_the_episode_length() -> None:
    cells = SweepSpec(policies=("gdn",), preset="small", tasks=("Relay-v0", "GearBot-v1"),
                      train_seeds=(0,)).cells()
    lengths = {t: sorted(c.context_length for c in cells if c.task == t)
               for t in {c.task for c in cells}}
    assert lengths["ltbench/Relay-v0"] == [16, 128, 160]  # 32 s at 5 Hz
    assert lengths["ltbench/GearBot-v1"] == [16, 128, 1024]
    assert all(c.control_hz == 5 for c in cells)


def test_prefix_cells_play_every_takeover_once_and_share_one_cached_plan(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from ltbench.evaluation import takeover

    recorded: list[str] = []
    real = takeover.prefix_plan

    def counting(task: str, *args: object, **kwargs: object) -> list[takeover.Takeover]:
        recorded.append(task)
        return real(task, *args, **kwargs)  # type: ignore[arg-type]

    monkeypatch.setattr(takeover, "prefix_plan", counting)
    spec = SweepSpec(policies=("expert", "random"), episodes=2, prefix="all")
    cache = tmp_path / "cache"
    first = run_sweep(spec, tmp_path / "out", workers=1, cache=str(cache), progress=False)
    rows = read_rows(first.results)
    assert recorded == ["ltbench/Relay-v0"]  # one plan for both cells
    # Relay: two stages hold a decision (tap B, press the button), on each seed
    assert Counter((r["policy"], r["takeover_stage"]) for r in rows) == {
        (p, s): 2 for p in ("expert", "random") for s in ("tap_b", "press_button")}
    assert all(r["prefix"] == "expert" for r in rows)
    expert = [r for r in rows if r["policy"] == "expert"]
    assert all(r["takeover_completed"] == "1" for r in expert)
    again = run_sweep(spec, tmp_path / "out", workers=1, cache=str(cache), progress=False)
    assert again.episodes == 0 and again.skipped == 2 and recorded == ["ltbench/Relay-v0"]
    # a lost takeover row is played again, and only it
    kept = [r for r in rows if not (r["policy"] == "random" and r["takeover_stage"] == "tap_b"
                                    and r["eval_seed"] == "1000001")]
    with first.results.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(kept)
    third = run_sweep(spec, tmp_path / "out", workers=1, cache=str(cache), progress=False)
    assert third.episodes == 1 and _keys(read_rows(first.results)) == _keys(rows)
    records = [json.loads(x) for x in (tmp_path / "out" / "cells.jsonl").read_text().splitlines()]
    assert all(r["eval_cpu_s"] > 0 and r["preset"] == "tiny" for r in records if r["eval_seeds"])


def test_dry_run_predicts_from_measured_costs_and_plays_nothing(tmp_path: Path) -> None:
    from ltbench.experiments.sweep.costs import dry_run, render_dry_run

    spec = SweepSpec(policies=("single_step", "expert"), episodes=4)
    cells = {c.label: c for c in spec.cells()}
    measured = tmp_path / "measured" / "cells.jsonl"
    measured.parent.mkdir()
    base = {"status": "ok", "preset": "tiny", "task": "ltbench/Relay-v0", "mode": "language",
            "context_length": 1, "probe_cpu_s": 0.0}
    lines = [
        {**base, "cell": cells["single_step"].cell_id, "policy": "single_step", "trained": True,
         "data_cpu_s": 120.0, "train_cpu_s": 600.0, "eval_cpu_s": 30.0,
         "eval_seeds": [1, 2, 3]},
        # a training that found its data in the cache: its 0.05 s is no collection's cost
        {**base, "cell": cells["single_step"].cell_id, "policy": "single_step", "trained": True,
         "data_cpu_s": 0.05, "train_cpu_s": 600.0, "eval_cpu_s": 30.0,
         "eval_seeds": [1, 2, 3]},
        {**base, "cell": cells["expert"].cell_id, "policy": "expert", "trained": False,
         "eval_cpu_s": 12.0, "eval_seeds": [1, 2]},
    ]
    measured.write_text("".join(json.dumps(x) + "\n" for x in lines))
    doc = dry_run(spec, tmp_path / "out", cache=str(tmp_path / "cache"),
                  costs=[tmp_path / "measured"])
    by = {r["cell"]: r for r in doc["cells"]}
    # data 2 + training 10 + 4 seeds at 10 s; 4 seeds at 6 s
    assert by[cells["single_step"].cell_id]["predicted_cpu_minutes"] == pytest.approx(
        (120 + 600 + 4 * 10) / 60)
    assert by[cells["expert"].cell_id]["predicted_cpu_minutes"] == pytest.approx(4 * 6 / 60)
    assert doc["predicted_cpu_minutes"] == pytest.approx((760 + 24) / 60)
    assert doc["unmeasured"] == 0 and not (tmp_path / "out").exists()
    text = render_dry_run(doc)
    assert cells["expert"].cell_id in text and "13.1 CPU minutes" in text
    # without a measurement the cell is unknown, not zero
    bare = dry_run(spec, tmp_path / "out", cache=str(tmp_path / "cache"))
    assert bare["unmeasured"] == 2 and "?" in render_dry_run(bare)


def test_dry_run_counts_a_collection_only_where_its_dataset_is_not_cached(
        tmp_path: Path) -> None:
    from ltbench.data.datasets import dataset_path
    from ltbench.experiments.sweep.cache import data_cached, expert_collection
    from ltbench.experiments.sweep.costs import dry_run

    spec = SweepSpec(policies=("single_step", "oracle_stage"), episodes=2, train_seeds=(0, 1))
    cells = list(spec.cells())
    measured = tmp_path / "cells.jsonl"
    # the single-step trainings found their data, the oracle's collected it:
    # the collection is the task's, so it is counted for single-step too
    measured.write_text("".join(json.dumps(
        {"status": "ok", "preset": "tiny", "task": "ltbench/Relay-v0", "mode": "language",
         "context_length": 1, "probe_cpu_s": 0.0, "cell": c.cell_id, "policy": c.label,
         "trained": True, "data_cpu_s": 300.0 if c.label == "oracle_stage" else 0.05,
         "train_cpu_s": 600.0, "eval_cpu_s": 0.0, "eval_seeds": [1]}) + "\n" for c in cells))
    datasets = tmp_path / "cache" / "datasets"

    def minutes() -> list[float]:
        doc = dry_run(spec, tmp_path / "out", cache=str(tmp_path / "cache"), costs=[measured])
        return [r["predicted_cpu_minutes"] for r in doc["cells"]]

    # each seed's demonstrations are collected once, by its first training
    seeds = [c.training.train_seed for c in cells if c.training is not None]
    first = [seeds.index(s) == i for i, s in enumerate(seeds)]
    assert minutes() == [(600 + 300 * f) / 60 for f in first]
    seed0 = next(c.training for c in cells if c.training and c.training.train_seed == 0)
    assert not data_cached(seed0, datasets)
    config = expert_collection(seed0, datasets)
    meta = dataset_path(config.out, config.dataset_id) / "data" / "metadata.json"
    meta.parent.mkdir(parents=True)
    meta.write_text("{}")
    assert data_cached(seed0, datasets)
    assert minutes() == [(600 + 300 * (f and s != 0)) / 60
                         for f, s in zip(first, seeds, strict=True)]


def test_the_code_version_follows_the_training_source_and_the_libraries(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib.metadata
    import shutil

    from ltbench.experiments.sweep import versions

    roots = {name: tmp_path / name for name in ("ltbench", "envs")}
    for name, root in roots.items():
        shutil.copytree(ROOT / name, root, ignore=shutil.ignore_patterns("__pycache__"))
    from ltbench.core import source

    real_folder = source.package_folder

    def folder(package: str) -> Path:  # the copies, found by the packages' names
        if package == "ltbench.envs":
            return roots["envs"]
        top, _, sub = package.partition(".")
        return roots[top].joinpath(*sub.split(".")) if top in roots else real_folder(package)

    monkeypatch.setattr(source, "package_folder", folder)

    def version() -> str:
        versions.code_version.cache_clear()
        return versions.code_version()

    first = version()
    with (roots["ltbench"] / "bench" / "train.py").open("a") as f:
        f.write("\n# a benchmark edit\n")
    with (roots["ltbench"] / "reporting" / "report.py").open("a") as f:
        f.write("\n# a report edit\n")
    assert version() == first  # neither can change a checkpoint
    with (roots["ltbench"] / "learning" / "model.py").open("a") as f:
        f.write("\n# a model edit\n")
    edited = version()
    assert edited != first
    with (roots["envs"] / "motion.py").open("a") as f:
        f.write("\n# an expert edit\n")
    expert = version()
    assert expert != edited
    real = importlib.metadata.version
    monkeypatch.setattr(importlib.metadata, "version",
                        lambda lib: "0.0" if lib == "torch" else real(lib))
    assert version() != expert
    versions.code_version.cache_clear()


def test_cached_demonstrations_follow_the_env_and_expert_code(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    from ltbench.core import source
    from ltbench.learning import pipeline as experiment

    envs = tmp_path / "envs"
    shutil.copytree(ROOT / "envs", envs, ignore=shutil.ignore_patterns("__pycache__"))
    real = source.package_folder
    monkeypatch.setattr(source, "package_folder",
                        lambda name: envs if name == "ltbench.envs" else real(name))
    experiment.data_version.cache_clear()
    before = experiment.data_version()
    with (envs / "pup_go_car.py").open("a") as f:
        f.write("\n# an expert edit\n")
    experiment.data_version.cache_clear()
    assert experiment.data_version() != before
    experiment.data_version.cache_clear()


def test_a_rerun_with_another_spec_is_refused_unless_it_only_adds_cells(tmp_path: Path) -> None:
    out, cache = tmp_path / "out", tmp_path / "cache"
    base = ["-m", "ltbench.cli.main", "sweep", "--episodes", "1", "--out", str(out), "--cache",
            str(cache), "--no-progress"]

    def sweep(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, *base, *args], capture_output=True, text=True,
                              timeout=300)

    assert sweep("--policies", "random").returncode == 0
    small = sweep("--policies", "random", "--preset", "small")
    assert small.returncode == 2 and "Traceback" not in small.stderr
    assert "preset ('tiny' there, 'small' here)" in small.stderr
    more = sweep("--policies", "random,expert")
    assert more.returncode == 2 and "--add-cells" in more.stderr
    assert sweep("--policies", "random,expert", "--add-cells").returncode == 0
    assert {r["policy"] for r in read_rows(out / "results.csv")} == {"random", "expert"}
    still = sweep("--policies", "random", "--preset", "small", "--add-cells")
    assert still.returncode == 2 and "preset" in still.stderr


def test_a_folder_written_before_a_field_was_added_still_takes_its_sweep(tmp_path: Path) -> None:
    spec = SweepSpec(policies=("oracle_stage",), tasks=("PupGoCar-v0",), preset="small")
    doc = json.loads(json.dumps(spec.as_dict(), sort_keys=True, default=str))
    for data in [doc["data"], *(v["data"] for v in doc["variants"].values())]:
        del data["driver"], data["rollouts"]  # as a spec.json of before the DAgger pools
    del doc["episodes"]  # and a field it lacks that this sweep sets
    (tmp_path / "spec.json").write_text(json.dumps(doc))
    check_folder_spec(tmp_path, spec)  # the added fields, unset, change nothing
    with pytest.raises(ConfigError, match="episodes"):
        check_folder_spec(tmp_path, replace(spec, episodes=10))  # set, an added field differs
    doc["data"]["driver"] = "single_step"
    (tmp_path / "spec.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="data"):
        check_folder_spec(tmp_path, spec)  # and a field the folder has is compared


def test_ray_rows_reach_the_folder_as_episodes_end_even_if_the_worker_dies(
        tmp_path: Path, local_ray: Any) -> None:
    from ray.util.queue import Queue

    from ltbench.experiments.sweep.backends import _drain
    from ltbench.experiments.sweep.jobs import Sink

    rows = Queue(actor_options={"num_cpus": 0})
    played = [{"task": "ltbench/Relay-v0", "policy": "random", "eval_seed": s, "score": 0.0,
               "success": False, "steps": 3} for s in (1, 2)]

    @local_ray.remote(max_retries=0)
    def plays_two_then_dies(queue: Any) -> None:
        sink = Sink(None, queue)
        for row in played:
            sink.row(row)
        os._exit(1)

    with pytest.raises(Exception, match=r"(?i)died|exit|crash"):
        local_ray.get(plays_two_then_dies.remote(rows))
    _drain(rows, tmp_path)
    assert [r["eval_seed"] for r in read_rows(tmp_path / "results.csv")] == ["1", "2"]


def test_env_threads_share_the_cores_among_the_jobs_at_once(
        monkeypatch: pytest.MonkeyPatch) -> None:
    from ltbench.experiments.sweep import run

    monkeypatch.setattr(run.os, "sched_getaffinity", lambda _: {0, 1})
    assert run.env_threads("local", workers=1, jobs=5) == 2  # one job at a time: both cores
    assert run.env_threads("local", workers=2, jobs=5) == 1  # two side by side: one each
    assert run.env_threads("local", workers=2, jobs=1) == 2  # one job, the other worker idle
    assert run.env_threads("ray", workers=1, jobs=1) == 1
    monkeypatch.setattr(run.os, "sched_getaffinity", lambda _: {0})
    assert run.env_threads("local", workers=1, jobs=1) == 1

"""``ltbench bench``: a shrunken run of every section, its JSON schema and
figures that must hold whatever the machine's load."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ltbench.bench import Sizes
from ltbench.core.errors import ConfigError
from ltbench.core.registry import task_specs
from ltbench.core.types import OBS_MODES
from ltbench.learning.model import COMMITS, DEFAULT_COMMIT

SEQUENCE_POLICIES = ("robottt", "gdn", "kv_transformer")
LEARNED = ("single_step", "history", "oracle_stage", "gdn", "kv_transformer", "robottt")
SHRUNK = ["--steps", "4", "--image-steps", "1", "--repeats", "1", "--render-frames", "1",
          "--positions", "16,2048", "--latency-repeats", "2", "--rollout-steps", "1",
          "--tbptt-contexts", "64,128", "--full-bptt-contexts", "32,64", "--segment", "16",
          "--memory-policies", "robottt",
          "--train-steps", "1", "--episodes", "2", "--eval-episodes", "2",
          "--num-envs", "2", "--vector-repeats", "1"]


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], str, Path]:
    out = tmp_path_factory.mktemp("bench")
    proc = subprocess.run([sys.executable, "-m", "ltbench.cli.main", "bench", "all", "--json",
                           "--out", str(out), *SHRUNK],
                          capture_output=True, text=True, check=True, timeout=600)
    return json.loads(proc.stdout), proc.stderr, out


def _positive(x: Any) -> bool:
    return isinstance(x, float | int) and math.isfinite(x) and x > 0


def test_env_figures_for_every_task_and_obs_mode(run: tuple[dict[str, Any], str, Path]) -> None:
    doc = run[0]
    tasks = {t.removeprefix("ltbench/") for t in task_specs()}
    assert set(doc["env"]) == tasks
    for task, per_mode in doc["env"].items():
        assert set(per_mode) == set(OBS_MODES), task
        for mode, r in per_mode.items():
            assert _positive(r["overhead_ratio"]) and _positive(r["bare_step_ms"]), (task, mode)
            assert (r["target"] == 1.3) == (mode in ("state", "privileged"))
            ant = doc["env_reference"]["Ant-v5"]["overhead_ratio"]
            assert r["met"] == (None if r["target"] is None
                                else r["overhead_ratio"] <= min(1.3, ant)), (task, mode)
        # four camera renders a step cost far more than the state observation
        assert per_mode["rgb"]["overhead_ratio"] > per_mode["state"]["overhead_ratio"]
        frames = doc["render"][task]["64x64"]["ms_per_frame"]
        assert set(frames) == {"top", "bottom", "left_wrist", "right_wrist"}
    assert _positive(doc["env_reference"]["Ant-v5"]["overhead_ratio"])


def test_policy_latency_sees_growth_only_in_the_kv_cache(
        run: tuple[dict[str, Any], str, Path]) -> None:
    policy = run[0]["policy"]
    assert set(policy) == set(SEQUENCE_POLICIES)
    for name, r in policy.items():
        assert set(r["latency_ms"]) == {"16", "2048"}
        assert _positive(r["latency_ratio_2048_16"])
        numel = r["state_numel"]
        if name == "kv_transformer":
            assert numel["2048"] == 128 * numel["16"]  # the cache holds every timestep
            assert r["latency_ratio_2048_16"] >= 2 and r["met"]
        else:
            assert numel["2048"] == numel["16"]  # a fixed-size state
        commits = set(COMMITS) if name == "robottt" else {DEFAULT_COMMIT}
        assert set(r["closed_loop"]) == commits
        for c in r["closed_loop"].values():
            assert _positive(c["real_time_factor"]) and c["preset"] == "small"


def test_train_memory_grows_with_full_bptt_more_than_with_tbptt(
        run: tuple[dict[str, Any], str, Path]) -> None:
    train = run[0]["train"]
    assert set(train) == set(LEARNED)
    r = train["robottt"]  # gdn's figures come from the same code (a process per case)
    assert r["full_bptt_memory_ratio_64_32"] > 1.5
    assert r["tbptt_memory_ratio_128_64"] < r["full_bptt_memory_ratio_64_32"]
    assert r["tbptt_met"] == (r["tbptt_memory_ratio_128_64"] <= 1.15)
    assert "tbptt_memory_mib" not in train["gdn"]  # not asked for
    for name in LEARNED:
        assert _positive(train[name]["throughput"]["timesteps_per_s"]), name
    for name in ("gdn", "robottt"):  # against single_step with their registers, interleaved
        ratio, vs = train[name]["throughput_ratio_to_single_step"], train[name][
            "throughput_vs_single_step"]
        assert _positive(ratio) and vs["registers"] == 4 and vs["met"] == (ratio >= 0.6)
    assert _positive(train["robottt"]["inner_gradient"]["ratio"])
    assert train["gdn"]["chunked_vs_recurrent"]["speedup"] > 1  # the point of the chunked form


def test_sweep_figures(run: tuple[dict[str, Any], str, Path]) -> None:
    sweep = run[0]["sweep"]
    for workers in (1, 2):
        pool = sweep["local_pool"][f"workers_{workers}"]
        assert pool["episodes"] == 2 and _positive(pool["episodes_per_hour"])
    assert _positive(sweep["local_pool"]["speedup_2_1"])
    vec = sweep["vector_eval"]
    assert vec["episodes"] == 2 and vec["num_envs"] == 2 and vec["env_threads"] == 2
    assert vec["steps"] > 0 and _positive(vec["speedup"]) and _positive(vec["speedup_threaded"])
    assert "vector_speedup_8" not in sweep  # only 8 episodes on 8 environments give it


def test_machine_and_files(run: tuple[dict[str, Any], str, Path]) -> None:
    doc, stderr, out = run
    assert {"python", "mujoco", "torch", "numpy", "cpus"} <= set(doc["machine"])
    assert set(doc["seconds"]) == {"env", "policy", "train", "sweep"}
    assert json.loads((out / "bench.json").read_text())["sizes"] == doc["sizes"]
    table = (out / "bench.txt").read_text()
    assert "Relay-v0" in table and "timesteps/s" in table and "episodes/h" in table
    assert "[bench] env: Relay-v0 state" in stderr  # progress goes to stderr


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"positions": (1024, 16)}, r"Got \(1024, 16\) for `positions`"),
    ({"tbptt_contexts": (1024,)}, "at least two"),
    ({"segment": 2048}, "need segment <= context"),
    ({"repeats": 0}, "must be >= 1"),
    ({"memory_policies": ("history",)}, r"Got \['history'\] in `memory_policies`"),
])
def test_sizes_are_checked(kwargs: dict[str, Any], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        Sizes(**kwargs)


def test_default_sizes_name_the_required_figures() -> None:
    sizes = Sizes()
    assert (sizes.positions[0], sizes.positions[-1]) == (16, 8192)
    assert sizes.tbptt_contexts == (1024, 8192) and sizes.full_bptt_contexts == (1024, 2048)

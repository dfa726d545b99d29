"""Collection: Minari round trip, determinism, seeds, video, DAgger, merge, and a SIGKILL."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import gymnasium as gym
import minari
import numpy as np
import pytest

import ltbench
from ltbench.cli.main import main as cli_main
from ltbench.core.errors import ConfigError, DatasetError
from ltbench.core.policy import ExpertPolicy, batch_obs
from ltbench.core.registry import task_specs
from ltbench.core.seeds import EVAL_SEED_START, check_eval_seeds
from ltbench.core.types import TaskSpec
from ltbench.data.collect import CollectConfig, CollectReport, collect
from ltbench.data.dagger import Intervention, InterventionRule
from ltbench.data.datasets import STAGING, iterate_raw, read_metadata, upgrade_entry_points
from ltbench.data.merge import merge_datasets
from ltbench.envs.relay import RelayEnv
from ltbench.learning.loader import SequenceLoader, read_episodes

HZ = 10
RELAY_ID = "ltbench/Relay-v0"


def _collect(out: Path, **kw: Any) -> CollectReport:
    args: dict[str, Any] = {"task": "Relay-v0", "episodes": 2, "out": str(out), "control_hz": HZ}
    return collect(CollectConfig(**{**args, **kw}))


@pytest.fixture(scope="module")
def expert_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("expert")
    _collect(out, episodes=2, seed=11, noise=0.1, obs_mode="privileged")
    return out


def test_expert_dataset_loads_with_minari_and_round_trips_exactly(
    expert_root: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(expert_root))
    dataset = minari.load_dataset("ltbench/Relay-v0/expert-privileged-train-v0")
    assert dataset.total_episodes == 2
    env = ltbench.make(RELAY_ID, control_hz=HZ, obs_mode="privileged")
    policy = ExpertPolicy(env, seed=0, noise=0.1)
    for k, episode in enumerate(dataset.iterate_episodes()):
        seed = 11 + k
        obs, info = env.reset(seed=seed)
        policy.reset(seeds=[seed])
        t = 0
        while True:
            for key, value in obs.items():
                stored = episode.observations[key][t]
                assert (stored == value) if isinstance(value, str) else np.array_equal(
                    stored, value), (key, t)
            assert episode.infos["stage"][t] == info["stage"]
            assert episode.infos["score"][t] == info["score"]
            assert episode.infos["phase"][t] == obs["phase"] == 0
            assert not episode.infos["is_correction"][t]
            action = policy.act(batch_obs(obs))[0]
            assert np.array_equal(episode.actions[t], action)
            assert np.array_equal(episode.infos["expert_action"][t], policy.clean[0])
            obs, reward, terminated, truncated, info = env.step(action)
            assert episode.rewards[t] == reward and episode.terminations[t] == terminated
            t += 1
            if terminated or truncated:
                break
        assert len(episode.actions) == t and len(episode.observations["proprio"]) == t + 1
        assert episode.infos["score"][t] == info["score"] == 1.0
    env.close()
    # The loader reads the same arrays (the final observation dropped).
    episodes = read_episodes(expert_root)
    raw = next(dataset.iterate_episodes())
    assert np.array_equal(episodes[0].obs["objects"], raw.observations["objects"][:-1])
    # A noisy expert's targets are the noise-free actions it recorded.
    assert not np.array_equal(raw.infos["expert_action"][:-1], raw.actions)
    assert np.array_equal(episodes[0].actions, raw.infos["expert_action"][:-1])
    assert episodes[0].instruction == raw.observations["instruction"][0]


def test_a_dataset_naming_the_old_top_level_entry_point_recovers_after_the_upgrade(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    """Datasets collected before the plugins moved under ``ltbench`` name
    ``envs.relay:RelayEnv``; ``ltbench upgrade-datasets`` makes them recover."""
    _collect(tmp_path, episodes=1, control_hz=5)
    meta_path = next(tmp_path.rglob("data/metadata.json"))
    doc = json.loads(meta_path.read_text())
    spec = json.loads(doc["env_spec"])
    assert spec["entry_point"] == "ltbench.envs.relay:RelayEnv"
    doc["env_spec"] = json.dumps({**spec, "entry_point": "envs.relay:RelayEnv"})
    meta_path.write_text(json.dumps(doc))  # as an old collection recorded it
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    recover = ("import minari; minari.load_dataset('ltbench/Relay-v0/expert-train-v0')"
               ".recover_environment()")
    before = subprocess.run([sys.executable, "-c", recover], capture_output=True, text=True,
                            cwd=tmp_path, timeout=120)  # away from the repository's folders
    assert before.returncode != 0 and "No module named 'envs'" in before.stderr
    assert cli_main(["upgrade-datasets", str(tmp_path)]) == 0
    assert "1 dataset(s) upgraded" in capsys.readouterr().out
    env = minari.load_dataset("ltbench/Relay-v0/expert-train-v0").recover_environment()
    assert type(env.unwrapped).__module__ == "ltbench.envs.relay"
    env.close()
    assert upgrade_entry_points(tmp_path) == []  # once is enough


def test_the_recovered_environment_truncates_at_the_time_limit_at_5_hz(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    _collect(tmp_path, episodes=1, control_hz=5)
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    dataset = minari.load_dataset("ltbench/Relay-v0/expert-train-v0")
    env = dataset.recover_environment()
    limit = round(task_specs()[RELAY_ID].episode_seconds * 5)
    try:
        assert env.unwrapped.control_hz == 5
        env.reset(seed=0)
        zeros = np.zeros(env.action_space.shape, np.float32)
        for t in range(1, limit + 1):
            _, _, terminated, truncated, _ = env.step(zeros)
            assert not terminated and truncated == (t == limit), t
    finally:
        env.close()


def test_dataset_metadata_names_env_split_seeds_and_versions(expert_root: Path) -> None:
    import mujoco

    meta = read_metadata(next(expert_root.glob("ltbench/Relay-v0/*")))
    assert meta["env_id"] == RELAY_ID and meta["split"] == "train"
    assert meta["env_kwargs"] == {"mode": "language", "obs_mode": "privileged", "control_hz": HZ}
    assert meta["seed_range"] == [11, 13] and meta["eval_seed_start"] == EVAL_SEED_START
    assert meta["collection_seed_range"] == [0, EVAL_SEED_START]
    assert meta["ltbench_version"] == ltbench.__version__
    assert meta["mujoco_version"] == mujoco.__version__ and meta["code_revision"]
    assert meta["episodes"] == 2 and meta["complete"] and meta["noise"] == 0.1
    import platform  # the host's name is in no metadata of a shared dataset

    folder = next(expert_root.glob("ltbench/Relay-v0/*"))
    assert "hostname" not in meta and all(
        platform.node() not in p.read_text() for p in folder.rglob("*.json"))


def test_same_seed_gives_the_same_dataset_with_one_or_two_workers(tmp_path: Path) -> None:
    one = _collect(tmp_path / "one", episodes=3, seed=3)
    two = _collect(tmp_path / "two", episodes=3, seed=3, workers=2)
    other = _collect(tmp_path / "other", episodes=3, seed=4)
    assert read_metadata(one.path)["content_sha256"] == read_metadata(two.path)["content_sha256"]
    assert read_metadata(one.path)["content_sha256"] != read_metadata(other.path)["content_sha256"]
    for a, b in zip(read_episodes(one.path), read_episodes(two.path), strict=True):
        assert np.array_equal(a.actions, b.actions)
        assert all(np.array_equal(a.obs[k], b.obs[k]) for k in a.obs)
    assert one.steps_per_second > 0 and two.workers == 2


def test_collection_and_evaluation_seeds_never_overlap() -> None:
    with pytest.raises(ConfigError, match=r"evaluation seeds start at 1000000.*999999\.\.1000000"):
        CollectConfig(task="Relay-v0", episodes=2, out="x", seed=999_999)
    with pytest.raises(ConfigError, match="collection seeds must lie in"):
        CollectConfig(task="Relay-v0", episodes=1, out="x", seed=-1)
    with pytest.raises(ConfigError, match="evaluation seeds start at 1000000"):
        check_eval_seeds(0, 10)
    check_eval_seeds(EVAL_SEED_START, 10)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--human-video"], "Relay-v0 has no demonstration phase: --human-video needs a task "
                            "with a one_shot mode"),
        (["--dagger", "expret"], "Did you mean 'expert'"),
        (["--checkpoint", "ck"], "--checkpoint goes with --dagger"),
        (["--split", "val"], "unknown split 'val'"),
        (["--perturb", "remove_roof"], "unknown perturbation hook 'remove_roof'"),
        (["--human-video", "--dagger", "expert"], "not allowed with argument"),
    ],
)
def test_a_wrong_collect_argument_prints_one_line_and_exits_2(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = cli_main(["collect", "--task", "Relay-v0", "--episodes", "1", "--out",
                         str(tmp_path), *args])
    except SystemExit as exit_:
        code = int(exit_.code or 0)
    err = capsys.readouterr().err
    assert code == 2 and len(err.strip().splitlines()) == 1, err
    assert message in err
    assert not any(tmp_path.iterdir())


# ------------------------------------------------------------- video
DEMO_STEPS = 6


class _OneShotRelay(RelayEnv):
    """Relay with a stand-in demonstration phase (the first steps of one_shot mode)."""

    modes = ("language", "one_shot")
    config = 0

    def split_configs(self, split: str) -> tuple[int, ...]:
        return {"train": (4, 2), "test": (1,)}[split]

    def _initialize_episode(self, options: dict[str, Any]) -> None:
        super()._initialize_episode(options)
        self.config = int(options.get("config", -1))

    def _phase(self) -> int:
        return int(self.mode == "one_shot" and self.step_count < DEMO_STEPS)


@pytest.fixture
def one_shot_task(monkeypatch: pytest.MonkeyPatch) -> str:
    task = "ltbench/OneShotRelay-v0"
    spec = TaskSpec(id=task, entry_point="", modes=("language", "one_shot"), hooks=(),
                    n_configs=5, split_sizes={"train": 2, "test": 1}, episode_seconds=4.0)
    monkeypatch.setitem(task_specs(), task, spec)
    monkeypatch.setitem(gym.registry, task, gym.envs.registration.EnvSpec(
        id=task, entry_point=f"{__name__}:_OneShotRelay", max_episode_steps=120))
    return task


def test_human_video_stores_the_demonstration_phase_only(one_shot_task: str,
                                                         tmp_path: Path) -> None:
    report = collect(CollectConfig(task=one_shot_task, episodes=3, out=str(tmp_path),
                                   kind="video", control_hz=HZ))
    assert report.dataset_id == "ltbench/OneShotRelay-v0/video-train-v0"
    episodes = read_episodes(report.path)
    assert [e.config for e in episodes] == [4, 2, 4]  # the train split's, in turn
    for e in episodes:
        assert e.kind == "video" and len(e) == DEMO_STEPS - 1
        assert (e.phase == 1).all() and not e.actions.any()
    loader = SequenceLoader(episodes + read_episodes(_collect(
        tmp_path / "robot", task=one_shot_task, episodes=2).path), context_length=32,
        chunk_size=4, batch_size=2, pair_video=True)
    batch = loader.sample()
    assert not batch.loss_mask[:, : DEMO_STEPS - 1].any()
    assert (batch.obs["phase"][:, : DEMO_STEPS - 1] == 1).all()


# ------------------------------------------------------------- DAgger
def test_intervention_rule_takes_over_after_patience_and_hands_back() -> None:
    rule = InterventionRule(deviation=0.3, patience_s=0.3, stall_s=100.0, takeover_s=0.4)
    iv = Intervention(rule, control_hz=10)  # patience 3 steps, takeover 4
    expert, bad, good = np.zeros(16), np.full(16, 0.5), np.full(16, 0.1)
    flags = [iv.step(bad, expert, 0) for _ in range(9)]
    flags += [iv.step(good, expert, 0) for _ in range(3)]  # still the expert's turn, then not
    assert flags == [False, False, True, True, True, True, False, False, True, True, True, True]
    assert iv.interventions == 2
    assert not iv.step(good, expert, 0)


def test_intervention_rule_takes_over_when_a_stage_stalls() -> None:
    iv = Intervention(InterventionRule(stall_s=0.5, takeover_s=0.2), control_hz=10)
    good = np.zeros(16)
    flags = [iv.step(good, good, 0) for _ in range(8)]
    assert flags == [False] * 4 + [True, True] + [False] * 2
    iv.reset(0)
    flags = [iv.step(good, good, t // 3) for t in range(12)]  # progress every 3 steps
    assert not any(flags)
    with pytest.raises(ConfigError, match="deviation must be > 0"):
        InterventionRule(deviation=0)


@pytest.fixture(scope="module")
def dagger_pools(tmp_path_factory: pytest.TempPathFactory) -> tuple[Any, Any]:
    root = tmp_path_factory.mktemp("dagger")
    noisy = _collect(root / "a", kind="dagger", policy="expert", noise=0.4, episodes=2, seed=20)
    rand = _collect(root / "b", kind="dagger", policy="random", episodes=2, seed=30)
    return noisy, rand


def test_dagger_with_a_noisy_expert_records_robot_and_correction_steps(
    dagger_pools: tuple[Any, Any]
) -> None:
    report = dagger_pools[0]
    assert report.dataset_id == "ltbench/Relay-v0/dagger-expert-train-v0"
    assert 0 < report.correction_fraction < 1 and report.interventions > 0
    assert report.robot_fraction + report.correction_fraction == pytest.approx(1.0)
    assert report.robot_steps + report.correction_steps == report.steps
    for episode, meta in iterate_raw(report.path):
        n = len(episode.actions)
        corr = episode.infos["is_correction"][:n]
        labels = episode.infos["expert_action"][:n]
        assert corr.any() and (~corr).any()
        assert np.array_equal(episode.actions[corr], labels[corr])  # corrections are the expert's
        assert (np.abs(episode.actions[~corr] - labels[~corr]).max(axis=1) > 0).all()
        assert meta["corrections"] == corr.sum() and meta["policy"] == "expert"
    assert read_metadata(report.path)["intervention_rule"] == {
        "deviation": 0.3, "patience_s": 0.5, "stall_s": 8.0, "takeover_s": 1.0}


def test_two_dagger_pools_merge_into_one(dagger_pools: tuple[Any, Any], tmp_path: Path) -> None:
    noisy, rand = dagger_pools
    path = merge_datasets([noisy.path, rand.path], tmp_path)
    assert path == tmp_path / "ltbench/Relay-v0/dagger-pool-train-v0"
    meta = read_metadata(path)
    assert meta["episodes"] == 4 and meta["policy"] == ["expert", "random"]
    assert meta["steps"] == noisy.steps + rand.steps
    assert meta["correction_steps"] == noisy.correction_steps + rand.correction_steps
    merged = read_episodes(path)
    sources = read_episodes(noisy.path) + read_episodes(rand.path)
    assert [e.source for e in merged] == [noisy.dataset_id] * 2 + [rand.dataset_id] * 2
    assert [e.meta["policy"] for e in merged] == ["expert", "expert", "random", "random"]
    for a, b in zip(merged, sources, strict=True):
        assert np.array_equal(a.actions, b.actions)
        assert np.array_equal(a.is_correction, b.is_correction) and a.seed == b.seed
        assert all(np.array_equal(a.obs[k], b.obs[k]) for k in a.obs)
    with pytest.raises(DatasetError, match="exists"):
        merge_datasets([noisy.path, rand.path], tmp_path)


# ------------------------------------------------------------- SIGKILL
def _run_collect(out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "ltbench.cli", "collect", "--task", "Relay-v0", "--episodes",
         "16", "--control-hz", str(HZ), "--out", str(out), "--seed", "40", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
    )


def test_a_killed_collection_leaves_no_complete_looking_dataset_and_resumes(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    out = tmp_path / "out"
    staging = out / STAGING / "ltbench__Relay-v0__expert-train-v0"
    proc = _run_collect(out)
    deadline = time.monotonic() + 60
    while len(list((staging / "episodes").glob("*.npz"))) < 3:
        assert proc.poll() is None, proc.communicate()
        assert time.monotonic() < deadline
        time.sleep(0.01)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.communicate()
    assert not list(out.glob("**/data/metadata.json"))
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out))
    with pytest.raises(FileNotFoundError):
        minari.load_dataset("ltbench/Relay-v0/expert-train-v0")
    with pytest.raises(DatasetError, match="no dataset"):
        read_episodes(out)
    (staging / "build" / "ltbench").mkdir(parents=True)  # as if killed while building
    kept = len(list((staging / "episodes").glob("*.npz")))

    proc = _run_collect(out, "--json")
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0, stderr
    assert f"resuming: {kept} of 16 episodes already collected" in stderr
    report = json.loads(stdout)
    assert report["status"] == "resumed" and report["resumed_episodes"] == kept
    reference = _collect(tmp_path / "ref", episodes=16, seed=40)
    assert (read_metadata(report["path"])["content_sha256"]
            == read_metadata(reference.path)["content_sha256"])
    assert not (out / STAGING).exists()

    proc = _run_collect(out)
    _, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 0 and "already complete" in stderr


def test_a_rerun_with_other_settings_starts_clean_and_says_so(tmp_path: Path) -> None:
    staging = tmp_path / STAGING / "ltbench__Relay-v0__expert-train-v0"
    (staging / "episodes").mkdir(parents=True)
    (staging / "manifest.json").write_text(json.dumps({"noise": 0.5}))
    (staging / "episodes" / "0000000.npz").write_bytes(b"stale")
    messages: list[str] = []
    report = collect(CollectConfig(task="Relay-v0", episodes=1, out=str(tmp_path),
                                   control_hz=HZ), log=messages.append)
    assert report.status == "clean" and report.resumed_episodes == 0
    assert messages[0].startswith("starting clean: discarded a partial collection with other "
                                  "settings")
    with pytest.raises(DatasetError, match="other settings exists"):
        collect(CollectConfig(task="Relay-v0", episodes=1, out=str(tmp_path), control_hz=HZ,
                              noise=0.2))


@pytest.mark.skipif("ltbench/Circuit-v0" not in task_specs(), reason="Circuit is not registered")
def test_circuit_human_video_holds_its_demonstration(tmp_path: Path) -> None:
    from ltbench.envs.circuit_configs import split_of

    report = collect(CollectConfig(task="Circuit-v0", episodes=1, out=str(tmp_path),
                                   kind="video", seed=2))
    (episode,) = read_episodes(report.path)
    assert episode.kind == "video" and (episode.phase == 1).all() and not episode.actions.any()
    assert episode.instruction == "assemble circuit" and split_of(episode.config) == "train"
    assert 5 * 30 < len(episode) < 25 * 30  # the demonstration lasts 10 to 20 s


# ------------------------------------------------- training on each kind
def test_robottt_trains_on_plain_paired_video_and_distillation_data(
    one_shot_task: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``ltbench train --policy robottt`` at tiny on demonstrations, on demonstration
    videos paired with robot episodes, and on DAgger rollouts in distillation
    mode; ``ltbench eval`` scores each checkpoint."""
    from ltbench.cli.main import main

    hz = {"control_hz": 5}
    video = collect(CollectConfig(task=one_shot_task, episodes=2, out=str(tmp_path / "v"),
                                  kind="video", **hz))
    robot = collect(CollectConfig(task=one_shot_task, episodes=2, out=str(tmp_path / "r"), **hz))
    dagger = collect(CollectConfig(task="Relay-v0", episodes=2, out=str(tmp_path / "d"),
                                   kind="dagger", policy="random", **hz))
    runs = {
        "plain": (["--data", robot.path], one_shot_task, "language"),
        "paired": (["--data", video.path, "--data", robot.path, "--pair-video"],
                   one_shot_task, "one_shot"),
        "distillation": (["--data", dagger.path, "--loader-mode", "distillation"],
                         "ltbench/Relay-v0", "language"),
    }
    for name, (data_args, task, mode) in runs.items():
        ckpt = tmp_path / name
        assert main(["train", "--policy", "robottt", "--task", task, "--context-length", "16",
                     *data_args, "--steps", "2", "--out", str(ckpt), "--json"]) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["steps"] == 2 and np.isfinite(doc["loss_last"]), name
        assert main(["eval", "--checkpoint", str(ckpt), "--task", task, "--mode", mode,
                     "--episodes", "1", "--json"]) == 0
        record = json.loads(capsys.readouterr().out.splitlines()[0])
        assert record["policy"] == "robottt" and record["mode"] == mode, name
    assert dagger.correction_steps > 0 and dagger.robot_steps > 0

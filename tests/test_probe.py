"""The memory probe (ltbench.evaluation.probe) on Relay's real decision points.

The policies are synthetic: :class:`LookupPolicy` remembers its last
``window`` observations and returns the expert chunk of a recorded timestep
whose last ``window`` observations match them (the audit's matching rule),
preferring a fixed branch (the later one: the larger ``hidden``) when
several branches match. With ``hidden`` in the match it is an oracle; with a window of one it
is memoryless; with a window of ``k`` it tells apart exactly the decisions
whose disambiguation distance is below ``k``.
"""

from __future__ import annotations

import argparse
import json
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import Policy
from ltbench.core.stats import proportion_interval
from ltbench.core.types import BoolMask, ObsBatch, PolicyMetadata
from ltbench.evaluation import aliasing, decisions, probe, takeover
from ltbench.reporting import probe_plots

TASK = "ltbench/Relay-v0"
HZ = 5
SEEDS = range(1_000_000, 1_000_012)


class LookupPolicy(Policy):
    """Synthetic policy: a table of recorded expert chunks, indexed by history."""

    metadata = PolicyMetadata(name="lookup")

    def __init__(self, probe_set: decisions.ProbeSet, *, window: int, with_hidden: bool = False,
                 num_envs: int = 1) -> None:
        super().__init__(num_envs)
        trajectories = [e.trajectory for e in probe_set.episodes]
        self.window, self.with_hidden = window, with_hidden
        self.context_length = window
        self.layout = trajectories[0].layout(with_hidden)
        self.features = np.vstack([t.feature_matrix(with_hidden) for t in trajectories])
        self.local = np.concatenate([np.arange(len(t)) for t in trajectories])
        self.hidden = np.vstack([t.hidden for t in trajectories])
        self.chunks = np.vstack([t.chunks() for t in trajectories])
        self.memory: list[deque[np.ndarray]] = [deque(maxlen=window) for _ in range(num_envs)]
        self.steps = np.zeros(num_envs, dtype=np.int64)

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        for i in np.flatnonzero(mask):
            self.memory[i].clear()
            self.steps[i] = 0

    def _candidates(self, i: int) -> np.ndarray:
        """Recorded timesteps whose last ``window`` observations match ours."""
        memory, t = self.memory[i], int(self.steps[i])
        ok = np.ones(len(self.features), dtype=bool)
        for m, match in enumerate(memory):  # m steps back
            shifted = np.zeros_like(ok)
            shifted[m:] = match[: len(match) - m]
            ok &= shifted & (self.local >= m)
        # a history that starts inside the window matches only one that starts there too
        return np.flatnonzero(ok & (self.local == t)) if t + 1 < self.window \
            else np.flatnonzero(ok)

    def act_chunk(self, obs: ObsBatch) -> np.ndarray:
        out = []
        for i in range(self.num_envs):
            frame = {k: obs[k][i] for k in obs}
            f = aliasing.flatten_observation(frame, with_hidden=self.with_hidden)
            match = aliasing.match_features(self.features, np.broadcast_to(f, self.features.shape),
                                            self.layout).match
            self.memory[i].appendleft(match)
            cands = self._candidates(i)
            if not cands.size:  # a history never recorded (the padding after an episode ends)
                cands = np.flatnonzero(match)
            near = np.linalg.norm(self.features[cands] - f, axis=1)
            # the later branch (larger hidden) first, then the nearest
            pick = min(range(len(cands)), key=lambda c: (tuple(-self.hidden[cands[c]]), near[c]))
            out.append(self.chunks[cands[pick]])
            self.steps[i] += 1
        return np.stack(out)

    def act(self, obs: ObsBatch) -> np.ndarray:
        return np.clip(self.act_chunk(obs)[:, 0], -1, 1).astype(np.float32)


@pytest.fixture(scope="module")
def relay() -> decisions.ProbeSet:
    return decisions.ProbeSet.collect(TASK, SEEDS, control_hz=HZ)


def test_worker_processes_record_the_same_episodes_in_order(relay: decisions.ProbeSet) -> None:
    pooled = decisions.ProbeSet.collect(TASK, SEEDS, control_hz=HZ, workers=2)
    assert [e.seed for e in pooled.episodes] == [e.seed for e in relay.episodes]
    for a, b in zip(pooled.episodes, relay.episodes, strict=True):
        assert np.array_equal(a.trajectory.features, b.trajectory.features)
        assert np.array_equal(a.trajectory.actions, b.trajectory.actions)
        assert a.obs.keys() == b.obs.keys()
        assert all(np.array_equal(a.obs[k], b.obs[k]) for k in a.obs)
    assert pooled.decisions == relay.decisions
    with pytest.raises(ConfigError, match="workers"):
        decisions.collect_episodes(TASK, [(1_000_000, None)], control_hz=HZ, workers=0)


def _score(ps: decisions.ProbeSet, window: int, with_hidden: bool = False,
           ) -> list[probe.DecisionScore]:
    policy = LookupPolicy(ps, window=window, with_hidden=with_hidden, num_envs=len(ps.episodes))
    chunks = probe.teacher_forced_chunks(policy, ps.episodes, "privileged")
    return probe.score_decisions(ps, chunks)


def test_relay_decisions_are_the_rise_from_pad_a_seen_from_both_branches(
        relay: decisions.ProbeSet) -> None:
    names = relay.stage_names
    stages = {(names[d.stage], names[d.alt_stage]) for d in relay.decisions}
    assert stages == {("tap_b", "press_button"), ("press_button", "tap_b")}
    assert len(relay.decisions) >= 2 * len(relay.episodes)
    # mutual pairs: each side is the other's alternative
    index = {(d.episode, d.timestep): d for d in relay.decisions}
    for d in relay.decisions:
        back = index[(d.alt_episode, d.alt_timestep)]
        assert (back.alt_episode, back.alt_timestep) == (d.episode, d.timestep)
    # the descents onto pad A pair up at 0.5 s but their futures re-converge
    assert relay.left_out["transient"] > 0 and relay.left_out["same_hidden"] > 0
    assert all(d.distance is not None and 8 <= d.distance <= 15 for d in relay.decisions)


def test_trajectories_match_the_audits_own_collection(relay: decisions.ProbeSet) -> None:
    ref = aliasing.collect_expert_trajectories(TASK, SEEDS[:1], control_hz=HZ)[0]
    mine = relay.episodes[0].trajectory
    np.testing.assert_array_equal(ref.features, mine.features)
    np.testing.assert_array_equal(ref.actions, mine.actions)
    np.testing.assert_array_equal(ref.hidden, mine.hidden)


def test_a_policy_that_sees_the_privileged_state_scores_one(relay: decisions.ProbeSet) -> None:
    scores = _score(relay, window=1, with_hidden=True)
    assert len(scores) == len(relay.decisions) and all(s.correct for s in scores)
    doc = probe.summarize(relay, scores)
    assert doc["accuracy"] == 1.0 and doc["decisions"] == len(scores)
    assert doc["accuracy_low"] > probe.CHANCE


def test_a_memoryless_policy_scores_chance_within_its_interval(relay: decisions.ProbeSet) -> None:
    scores = _score(relay, window=1)
    doc = probe.summarize(relay, scores)
    assert doc["chance"] == 0.5
    assert doc["accuracy_low"] <= 0.5 <= doc["accuracy_high"]
    # it takes one branch wherever the observation is aliased
    assert doc["by_stage"]["tap_b"]["accuracy"] == 0.0
    assert doc["by_stage"]["press_button"]["accuracy"] == 1.0


def test_context_shorter_than_the_distance_is_at_chance_and_longer_is_not(
        relay: decisions.ProbeSet) -> None:
    distances = [d.distance or 0 for d in relay.decisions]  # none is None on Relay
    window = min(distances) + 1  # sees the first difference of the nearest decisions only
    scores = _score(relay, window=window)
    near = [s.correct for s, d in zip(scores, distances, strict=True) if d < window]
    far = [s.correct for s, d in zip(scores, distances, strict=True) if d >= window]
    assert near and far
    near_iv, far_iv = proportion_interval(sum(near), len(near)), proportion_interval(sum(far),
                                                                                    len(far))
    assert near_iv.low > 0.5 and near_iv.mean == 1.0
    assert far_iv.low <= 0.5 <= far_iv.high


def test_distance_is_the_first_offset_where_the_histories_differ(
        relay: decisions.ProbeSet) -> None:
    d = relay.decisions[0]
    a = relay.episodes[d.episode].trajectory
    b = relay.episodes[d.alt_episode].trajectory
    layout = a.layout(with_hidden=False)
    assert d.distance is not None
    for m in range(1, d.distance):
        assert aliasing.match_features(a.features[d.timestep - m], b.features[d.alt_timestep - m],
                                       layout).match
    assert not aliasing.match_features(a.features[d.timestep - d.distance],
                                       b.features[d.alt_timestep - d.distance], layout).match
    assert decisions.disambiguation_distance(a, 3, a, 3) is None  # one history: never


def test_distance_is_robust_to_timing_and_points_at_the_evidence(
        relay: decisions.ProbeSet) -> None:
    """``b`` is ``a`` with one frame shown twice late in the history (it waited
    a step) and its first frames moved 5 cm: lockstep comparison sees a
    difference right after the repeated frame, the alignment only at the
    moved frames."""
    from dataclasses import replace

    a = relay.episodes[0].trajectory
    layout = a.layout(with_hidden=False)
    arm = max(layout.points, key=lambda p: float(np.abs(np.diff(a.features[:, p], axis=0)).sum()))
    ta = len(a) - 1
    moving = [w for w in range(1, ta - 2) if np.linalg.norm(
        a.features[w, arm] - a.features[w - 1, arm]) > 2 * aliasing.POSITION_TOLERANCE_M]
    w, moved = moving[-1], 5  # the repeated frame; frames 0..moved of b are moved

    def warped(x: np.ndarray) -> np.ndarray:
        return np.concatenate([x[: w + 1], x[w: w + 1], x[w + 1:]])

    features = warped(a.features)
    features[: moved + 1, arm] += 0.05
    b = replace(a, features=features, hidden=warped(a.hidden), stage=warped(a.stage),
                actions=warped(a.actions), instructions=tuple(warped(
                    np.array(a.instructions, dtype=object))))
    lockstep = next(m for m in range(1, ta + 1) if not aliasing.match_features(
        a.features[ta - m], b.features[ta + 1 - m], layout).match)
    assert lockstep == ta - w + 1  # just before the repeated frame: a timing difference
    assert decisions.disambiguation_distance(a, ta, b, ta + 1) == ta - moved
    # the same history waited on, no moved frames: it never differs
    same = replace(b, features=warped(a.features))
    assert decisions.disambiguation_distance(a, ta, same, ta + 1) is None
    assert [probe.distance_bin(x)[1] for x in (1, 2, 3, 4, 7, 8, None)] == \
        ["1", "2-3", "2-3", "4-7", "4-7", "8-15", "never"]


def test_the_expert_reference_is_one_and_a_short_chunk_is_held(relay: decisions.ProbeSet) -> None:
    scores = probe.score_decisions(relay, probe.expert_chunks(relay))
    assert all(s.correct and s.dist_expert == 0.0 for s in scores)
    chunk = np.arange(32, dtype=np.float64).reshape(2, 16)
    np.testing.assert_array_equal(probe.fit_chunk(chunk, 4)[2:], np.repeat(chunk[-1:], 2, 0))
    np.testing.assert_array_equal(probe.fit_chunk(chunk, 1), chunk[:1])


def test_state_view_hides_the_privileged_keys() -> None:
    keys = ["proprio", "objects", "phase", "hidden", "stage", "instruction"]
    assert probe.policy_keys(keys, "state") == ["objects", "phase", "proprio"]
    assert "stage" in probe.policy_keys(keys, "privileged")
    with pytest.raises(ConfigError, match="obs_mode must be one of"):
        probe.policy_keys(keys, "lidar")


def test_closed_loop_takes_the_branch_the_policy_remembers(relay: decisions.ProbeSet) -> None:
    small = decisions.ProbeSet.from_episodes(TASK, "language", HZ, relay.episodes[:2])

    def build(window: int, with_hidden: bool) -> takeover.PolicyBuilder:
        return lambda env, n: LookupPolicy(small, window=window, with_hidden=with_hidden,
                                           num_envs=n)

    oracle = takeover.closed_loop(small, build(1, True), obs_mode="privileged")
    assert len(oracle) == 4 and all(t.outcome == "right" for t in oracle)
    memoryless = takeover.closed_loop(small, build(1, False), obs_mode="privileged")
    outcome = {(small.stage_names[t.stage], t.outcome) for t in memoryless}
    # it always takes the later branch: the button, pressed too early after the first tap
    assert outcome == {("tap_b", "wrong"), ("press_button", "right")}


def test_one_shot_decisions_pair_targets_on_one_layout() -> None:
    from ltbench.envs.circuit_configs import split_ids

    ps = decisions.ProbeSet.collect("Circuit-v0", [1_000_000], control_hz=HZ, mode="one_shot",
                                configs=2)
    configs = [e.config for e in ps.episodes]
    assert len(set(configs)) == 2 and set(configs) <= set(split_ids("test"))
    assert {e.seed for e in ps.episodes} == {1_000_000}
    assert ps.decisions and all(d.episode != d.alt_episode for d in ps.decisions)
    for d in ps.decisions:  # the robot's first step; one step back the demonstration differs
        episode = ps.episodes[d.episode]
        assert ps.stage_names[d.stage] == "place_first" and d.distance == 1
        assert episode.obs["phase"][d.timestep] == 0 and episode.obs["phase"][d.timestep - 1] == 1
    rows = probe.ProbeResult(ps, probe.RunInfo("x", "state", 1),
                             probe.score_decisions(ps, probe.expert_chunks(ps)), None, {}).rows()
    assert {(r["config"], r["alt_config"]) for r in rows} == {tuple(configs), tuple(configs[::-1])}


# ------------------------------------------------------------------- the CLI
def _cli(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, str]:
    from ltbench.cli.arguments import ArgumentParser
    from ltbench.cli.probe import register_probe

    parser = ArgumentParser(prog="ltbench")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    register_probe(sub)
    args: argparse.Namespace = parser.parse_args(argv)
    code = int(args.func(args))
    return code, capsys.readouterr().out


def test_cli_random_policy_json_and_csv_rows(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    csv_path = tmp_path / "probe.csv"
    argv = ["probe", "--policy", "random", "--task", "Relay-v0", "--control-hz", "5",
            "--episodes", "3", "--json", "--csv", str(csv_path), "--train-seed", "0"]
    code, out = _cli(argv, capsys)
    doc = json.loads(out)
    assert code == 0
    for key in ("accuracy", "accuracy_low", "accuracy_high", "chance", "decisions"):
        assert key in doc
    assert doc["decisions"] > 0 and doc["chance"] == 0.5
    assert doc["accuracy_low"] <= doc["accuracy"] <= doc["accuracy_high"]
    rows = probe.read_probe_rows(csv_path)
    assert len(rows) == doc["decisions"] == doc["csv_rows_written"]
    assert {r["policy"] for r in rows} == {"random"} and rows[0]["train_seed"] == "0"
    _, again = _cli(argv, capsys)  # a rerun skips the rows already there
    assert json.loads(again)["csv_rows_written"] == 0
    assert len(probe.read_probe_rows(csv_path)) == len(rows)


def test_plot_draws_context_scaling_with_reference_lines(relay: decisions.ProbeSet,
                                                         tmp_path: Path) -> None:
    rows: list[dict[str, Any]] = []
    scores = {window: _score(relay, window=window) for window in (1, 16)}
    for name, window in (("single_step", 1), ("history", 1), ("gdn", 1), ("gdn", 16)):
        info = probe.RunInfo(name, "state", window)
        rows += probe.ProbeResult(relay, info, scores[window], None, {}).rows()
    fig = probe_plots.probe_figure(rows)
    left = fig.axes[0]
    labels = left.get_legend_handles_labels()[1]
    assert "chance (0.5)" in labels and "expert (1.0 by construction)" in labels
    assert any(label.startswith("memoryless (single_step)") for label in labels)
    assert "gdn" in labels and left.get_xscale() == "log"
    png, svg = probe_plots.plot_probe(rows, tmp_path / "probe")
    assert png.stat().st_size > 0 and "Memory probe" in svg.read_text()


def test_a_checkpoint_sets_policy_obs_mode_rate_and_context(tmp_path: Path) -> None:
    import ltbench
    from ltbench.core.policy import make_policy
    from ltbench.core.presets import preset
    from ltbench.learning.learned import LearnedPolicy, PolicySpec, save_checkpoint
    from ltbench.learning.pipeline import model_overrides

    env = ltbench.make(TASK, obs_mode="state", control_hz=HZ)
    learned = make_policy("single_step", env, seed=0,
                          model=model_overrides(preset("tiny"), "single_step"))
    env.close()
    assert isinstance(learned, LearnedPolicy)
    spec = PolicySpec(name="single_step", model=learned.spec.model, context_length=1,
                      obs_mode="state", control_hz=HZ, trained_on="untrained")
    save_checkpoint(tmp_path / "ckpt", learned.model, spec)
    result = probe.run_probe(TASK, checkpoint=str(tmp_path / "ckpt"), episodes=2)
    doc = result.document
    assert (doc["policy"], doc["obs_mode"], doc["control_hz"], doc["context_length"]) == \
        ("single_step", "state", HZ, 1)
    assert doc["decisions"] == len(result.scores) > 0
    with pytest.raises(ConfigError, match="trained on obs_mode 'state'"):
        probe.run_probe(TASK, checkpoint=str(tmp_path / "ckpt"), obs_mode="privileged")


@pytest.mark.parametrize("argv, error, match", [
    (["--task", "Relay-v0"], ConfigError, "exactly one of"),
    (["--task", "Relay-v0", "--policy", "nope"], UnknownNameError, "unknown policy 'nope'"),
    (["--task", "Nope-v0", "--policy", "random"], UnknownNameError, "unknown task"),
    (["--task", "Relay-v0", "--policy", "random", "--mode", "one_shot"], UnknownNameError,
     "unknown mode 'one_shot'"),
    (["--task", "Relay-v0", "--policy", "random", "--seed", "5"], ConfigError,
     "evaluation seeds start at"),
    (["--task", "Relay-v0", "--policy", "random", "--obs-mode", "lidar"], ConfigError,
     "obs_mode must be one of"),
])
def test_bad_input_raises_a_clear_error(argv: list[str], error: type[Exception],
                                        match: str) -> None:
    kwargs: dict[str, Any] = {}
    for flag, value in zip(argv[::2], argv[1::2], strict=True):
        kwargs[flag[2:].replace("-", "_")] = int(value) if flag == "--seed" else value
    task = kwargs.pop("task")
    with pytest.raises(error, match=match):
        probe.run_probe(task, control_hz=HZ, episodes=1, **kwargs)


def test_cli_argument_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        _cli(["probe", "--task", "Relay-v0", "--policy", "random", "--checkpoint", "x"],
             capsys)
    assert exc.value.code == 2
    assert "not allowed with" in capsys.readouterr().err
    with pytest.raises(ConfigError, match="is not a checkpoint"):
        probe.run_probe(TASK, checkpoint="/nonexistent", episodes=1)

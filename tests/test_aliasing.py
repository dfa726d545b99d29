"""The aliasing audit and the stage probe (DESIGN 3.2), on Relay and on
synthetic observations whose answer is known."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pytest

from ltbench.core.errors import UnknownNameError
from ltbench.evaluation.aliasing import (
    ACTION_THRESHOLD,
    ANGLE_TOLERANCE_DEG,
    POSITION_TOLERANCE_M,
    FeatureLayout,
    Trajectory,
    audit,
    collect_expert_trajectories,
    flatten_observation,
    match_features,
    matched_pairs,
    probe_stage,
    quaternion_angle_deg,
)

RELAY = "ltbench/Relay-v0"
LAYOUT = FeatureLayout(n_arms=2, n_objects=3, n_hidden=0)


@pytest.fixture(scope="module")
def relay_trajectories() -> list[Trajectory]:
    return collect_expert_trajectories(RELAY, range(6), control_hz=30)


# --------------------------------------------------------------------- Relay
def test_expert_trajectories_record_every_decision(relay_trajectories: list[Trajectory]) -> None:
    traj = relay_trajectories[0]
    assert traj.features.shape == (len(traj), LAYOUT.size)
    assert traj.hidden.shape == (len(traj), 4) and traj.actions.shape == (len(traj), 16)
    assert traj.chunk_steps == 15  # 0.5 s at 30 Hz
    assert traj.stage[0] == 0 and traj.stage[-1] == 3  # the last decision presses the button
    assert np.all(np.diff(traj.stage) >= 0)
    chunks = traj.chunks()
    np.testing.assert_array_equal(chunks[-1], np.repeat(traj.actions[-1:], 15, axis=0))
    np.testing.assert_array_equal(chunks[3, 2], traj.actions[5])


def test_relay_audit_finds_the_pad_a_decision(relay_trajectories: list[Trajectory]) -> None:
    report = audit(relay_trajectories, with_hidden=False)
    json.dumps(report)
    assert report["aliased_decision_points"] > 0
    assert report["stage_pairs"].get("tap_b|press_button", 0) > 0
    assert report["episodes"] == 6
    assert report["timesteps"] == sum(len(t) for t in relay_trajectories)
    decisions = [p for p in report["points"] if set(p["stages"]) == {"tap_b", "press_button"}]
    assert decisions, "the listed points should include the decision after pad A"
    for point in report["points"]:
        assert point["max_position_deviation_m"] <= POSITION_TOLERANCE_M
        assert point["max_angle_deviation_deg"] <= ANGLE_TOLERANCE_DEG
        assert point["action_difference"] > ACTION_THRESHOLD
    # after pad A the expert goes left to B or right to the button: a reversal
    assert max(p["action_difference"] for p in decisions) > 1.0


def test_relay_audit_with_hidden_finds_none(relay_trajectories: list[Trajectory]) -> None:
    report = audit(relay_trajectories, with_hidden=True)
    assert report["aliased_decision_points"] == 0
    assert report["points"] == [] and report["stage_pairs"] == {}
    assert report["matching_pairs"] > 0  # observations still match, but never across stages


def test_neighbouring_timesteps_never_count(relay_trajectories: list[Trajectory]) -> None:
    pairs = matched_pairs(relay_trajectories, with_hidden=False)
    same = pairs.trajectory[:, 0] == pairs.trajectory[:, 1]
    near = same & (np.abs(pairs.timestep[:, 0] - pairs.timestep[:, 1]) <= 2)
    assert near.sum() > 100
    assert pairs.action_difference[near].max() < ACTION_THRESHOLD / 2


def test_relay_stage_probe_meets_the_targets() -> None:
    report = probe_stage(RELAY, train_seeds=range(8), test_seeds=range(100, 104))
    json.dumps(report)
    assert {tuple(p["stages"]) for p in report["pairs"]} == {
        ("tap_b", "press_button"), ("tap_a", "tap_a_again")}
    for pair in report["pairs"]:
        assert pair["n_test"] >= 50
        assert pair["accuracy"] <= 0.60
        assert pair["accuracy_with_hidden"] >= 0.95
        assert pair["accuracy_planted_leak"] >= 0.95


def test_unknown_task_is_named() -> None:
    with pytest.raises(UnknownNameError, match="Did you mean 'Relay-v0'"):
        collect_expert_trajectories("ltbench/Rellay-v0", [0])


# ---------------------------------------------------------- the matching rule
def _obs(**changes: Any) -> dict[str, Any]:
    proprio = np.zeros((2, 9))
    proprio[:, :3] = [[-0.4, -0.3, 0.9], [0.1, 0.0, 0.85]]
    proprio[:, 3] = 1.0
    proprio[:, 7] = 0.02
    objects = np.zeros((3, 8))
    objects[:, :3] = [[0.0, 0.05, 0.78], [-0.3, 0.0, 0.78], [0.3, 0.1, 0.78]]
    objects[:, 3] = 1.0
    objects[:, 7] = 1.0
    obs: dict[str, Any] = {"proprio": proprio, "objects": objects, "phase": 0,
                           "instruction": "x", "hidden": np.array([1.0, 0.0, 0.0, 0.0])}
    for key, (index, value) in changes.items():
        obs[key] = obs[key].copy()
        obs[key][index] = value
    return obs


def _matches(a: dict[str, Any], b: dict[str, Any], with_hidden: bool = False) -> bool:
    layout = FeatureLayout(2, 3, 4 if with_hidden else 0)
    result = match_features(flatten_observation(a, with_hidden),
                            flatten_observation(b, with_hidden), layout)
    return bool(result.match)


def _quat_z(degrees: float) -> np.ndarray:
    half = np.radians(degrees) / 2
    return np.array([np.cos(half), 0.0, 0.0, np.sin(half)])


@pytest.mark.parametrize(
    ("key", "index"),
    [("proprio", (1, 0)), ("objects", (0, 1)), ("objects", (2, 2)), ("proprio", (0, 7))],
    ids=["palm x", "pad y", "button z", "finger opening"],
)
@pytest.mark.parametrize(("delta", "expected"), [(0.004, True), (0.006, False)])
def test_positions_match_within_5_mm(key: str, index: tuple[int, int], delta: float,
                                     expected: bool) -> None:
    base = _obs()
    moved = _obs(**{key: (index, base[key][index] + delta)})
    assert _matches(base, moved) is expected


@pytest.mark.parametrize(("dx", "dy", "expected"), [(0.0024, 0.0032, True),
                                                   (0.0036, 0.0048, False)])
def test_position_deviation_is_a_distance_in_metres(dx: float, dy: float,
                                                    expected: bool) -> None:
    base = _obs()
    moved = _obs(objects=((1, slice(0, 2)), base["objects"][1, :2] + [dx, dy]))
    result = match_features(flatten_observation(base, False), flatten_observation(moved, False),
                            LAYOUT)
    # 4 mm and 6 mm away: the distance counts, not each coordinate (both < 5 mm)
    assert result.max_position_deviation_m == pytest.approx(np.hypot(dx, dy))
    assert bool(result.match) is expected


@pytest.mark.parametrize(("degrees", "expected"), [(2.0, True), (4.0, False)])
@pytest.mark.parametrize(("key", "index"), [("proprio", (1, slice(3, 7))),
                                            ("objects", (2, slice(3, 7)))])
def test_orientations_match_within_3_degrees(key: str, index: tuple[int, slice], degrees: float,
                                             expected: bool) -> None:
    assert _matches(_obs(), _obs(**{key: (index, _quat_z(degrees))})) is expected


def test_quaternion_sign_does_not_matter() -> None:
    q = _quat_z(30.0)
    assert quaternion_angle_deg(q, -q) == pytest.approx(0.0, abs=1e-9)
    assert quaternion_angle_deg(q, _quat_z(31.0)) == pytest.approx(1.0)
    assert _matches(_obs(objects=((0, slice(3, 7)), q)), _obs(objects=((0, slice(3, 7)), -q)))


@pytest.mark.parametrize(
    ("key", "index", "value"),
    [("objects", (1, 7), 0.0), ("proprio", (1, 8), 1.0)],
    ids=["visible", "holding"],
)
def test_flags_must_be_identical(key: str, index: tuple[int, int], value: float) -> None:
    assert not _matches(_obs(), _obs(**{key: (index, value)}))


def test_phase_must_be_identical() -> None:
    assert not _matches(_obs(), {**_obs(), "phase": 1})


def test_unseen_objects_match_each_other() -> None:
    unseen = _obs(objects=((1, slice(None)), np.zeros(8)))
    assert _matches(unseen, _obs(objects=((1, slice(None)), np.zeros(8))))
    assert not _matches(unseen, _obs())


def test_hidden_counts_only_with_hidden() -> None:
    changed = _obs(hidden=(1, 1e-5))
    assert _matches(_obs(), changed, with_hidden=False)
    assert not _matches(_obs(), changed, with_hidden=True)
    assert _matches(_obs(), _obs(hidden=(1, 1e-7)), with_hidden=True)


# ------------------------------------------------------ synthetic trajectories
def _line_trajectory(seed: int, direction: float, instruction: str = "x") -> Trajectory:
    """The right palm moving 1 cm a step along x, whatever the actions say."""
    steps = 10
    features = np.stack([flatten_observation(
        _obs(proprio=((1, 0), 0.01 * t)), with_hidden=False) for t in range(steps)])
    actions = np.zeros((steps, 16))
    actions[:, 8] = 0.5 * direction
    return Trajectory(task=RELAY, seed=seed, features=features, hidden=np.zeros((steps, 4)),
                      stage=np.zeros(steps, dtype=np.int64), actions=actions,
                      stage_names=("go", "done"), instructions=(instruction,) * steps,
                      chunk_steps=3)


def test_opposite_actions_at_identical_observations_are_flagged() -> None:
    report = audit([_line_trajectory(0, +1.0), _line_trajectory(1, -1.0)], with_hidden=False)
    assert report["aliased_decision_points"] == 10
    assert report["stage_pairs"] == {"go|go": 10}
    for point in report["points"]:
        assert point["seeds"] == [0, 1] and point["timesteps"][0] == point["timesteps"][1]
        assert point["action_difference"] == pytest.approx(1.0)
        assert point["max_position_deviation_m"] == 0.0


def test_identical_actions_are_not_flagged() -> None:
    report = audit([_line_trajectory(0, +1.0), _line_trajectory(1, +1.0)], with_hidden=False)
    assert report["matching_pairs"] == 10
    assert report["aliased_decision_points"] == 0


def test_different_instructions_never_match() -> None:
    report = audit([_line_trajectory(0, +1.0), _line_trajectory(1, -1.0, "y")],
                   with_hidden=False)
    assert report["matching_pairs"] == 0


def test_relay_stage_probe_at_5_hz_finds_chance_and_the_hidden_state() -> None:
    report = probe_stage(RELAY, train_seeds=range(6), test_seeds=range(100, 103), control_hz=5)
    for pair in report["pairs"]:
        assert pair["n_test"] > 0
        assert pair["accuracy"] <= 0.65
        assert pair["accuracy_with_hidden"] >= 0.95


def test_probe_stage_reports_a_pair_without_test_points(
        monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]) -> None:
    from ltbench.cli.main import main
    from ltbench.evaluation import aliasing

    empty = {"stages": ["roof_screw", "wheel_screw"], "n_test": 0, "accuracy": None,
             "accuracy_with_hidden": None, "accuracy_planted_leak": None}
    scored = {"stages": ["a", "b"], "n_test": 8, "accuracy": 0.5,
              "accuracy_with_hidden": 1.0, "accuracy_planted_leak": 1.0}
    doc = {"task": "ltbench/PupGoCar-v0", "pairs": [empty, scored], "accuracy": 0.5,
           "accuracy_with_hidden": 1.0, "accuracy_planted_leak": 1.0}
    monkeypatch.setattr(aliasing, "probe_stage", lambda *a, **k: doc)
    assert main(["probe-stage", "--task", "PupGoCar-v0", "--control-hz", "5"]) == 0
    human = capsys.readouterr().out
    assert "roof_screw vs wheel_screw" in human and "no aliased test points (n=0)" in human
    assert "plain 0.500" in human
    assert main(["probe-stage", "--task", "PupGoCar-v0", "--control-hz", "5", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["pairs"][0]["n_test"] == 0

"""PupGoCar-v0: milestones from saved states, tolerances, rubric rules,
perturbations, the expert prefix, the hidden screw tightness, the audit of
the aliased points and the expert's gradual speed-ups.

One noise-free expert episode (seed 0) is run once per module; the state
about a second before each milestone is saved from it (``get_state``), and
each milestone test starts there, drives the expert to exactly that
milestone and stops.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from task_helpers import expert_until, make_task, mujoco_warnings, unwrapped_as

import ltbench  # noqa: F401  (registers the other tasks)
from ltbench.envs.base import MAX_SPEED, grasp_weld
from ltbench.envs.mechanics import DRILL_TOLERANCE, SNAP_TOLERANCE
from ltbench.envs.parts import set_free_pose, set_site_pose
from ltbench.envs.pup_go_car import (
    ACCEL,
    FAST,
    MILESTONES,
    PLACE_TOLERANCE,
    START_SPEED,
    M,
    PupGoCarEnv,
    remove_roof,
    remove_tire,
)
from ltbench.envs.specs import PUP_GO_CAR
from ltbench.evaluation.aliasing import Trajectory, audit, chunk_steps_for, flatten_observation

NAMES = [name for name, _ in MILESTONES]
VALUES = dict(MILESTONES)
LEAD_STEPS = 30
"""The saved state lies this many control steps (1 s) before its milestone."""


def _make(**kwargs: Any) -> gym.Env[Any, Any]:
    return make_task(PUP_GO_CAR, **kwargs)


def _car(env: gym.Env[Any, Any]) -> PupGoCarEnv:
    return unwrapped_as(env, PupGoCarEnv)


@pytest.fixture(scope="module")
def episode() -> Iterator[dict[str, Any]]:
    """One expert episode: the saved states before each milestone, the infos
    and rewards of every step."""
    env = _make(obs_mode="privileged")
    u = _car(env)
    obs, info = env.reset(seed=0)
    recent: deque[dict[str, Any]] = deque(maxlen=LEAD_STEPS + 1)
    saved: dict[str, dict[str, Any]] = {}
    infos, rewards, obs_log, actions = [info], [0.0], [obs], []
    since = u.get_state()
    while True:
        recent.append(u.get_state())
        before = u.task_state.reached
        actions.append(u.expert_action())
        obs, reward, terminated, truncated, info = env.step(actions[-1])
        infos.append(info)
        rewards.append(float(reward))
        obs_log.append(obs)
        if u.task_state.reached > before:
            name = NAMES[before]
            # a second before, but never before the previous milestone
            saved[name] = recent[0] if recent[0]["step_count"] >= since["step_count"] else since
            since = u.get_state()
            recent.clear()
        if terminated or truncated:
            break
    yield {"env": env, "saved": saved, "infos": infos, "rewards": rewards, "obs": obs_log,
           "actions": actions, "warnings": mujoco_warnings(u)}
    env.close()


# ------------------------------------------------------------ the episode
def test_expert_completes_in_about_ninety_seconds(episode: dict[str, Any]) -> None:
    last = episode["infos"][-1]
    assert last["success"] and last["score"] == 1.0 and last["broken"] is None
    seconds = (len(episode["infos"]) - 1) / 30
    assert 60 < seconds < 120 < PUP_GO_CAR.episode_seconds
    assert episode["warnings"] == {}
    assert last["stages"] == [*NAMES[1:], "done"]


def test_rubric_parts_add_up_and_reward_is_score_change(episode: dict[str, Any]) -> None:
    previous = 0.0
    for info, reward in zip(episode["infos"], episode["rewards"], strict=True):
        parts = {k: v for k, v in info.items() if k.startswith("rubric/")}
        assert set(parts) == {f"rubric/{n}" for n in NAMES}
        assert sum(parts.values()) == pytest.approx(info["score"], abs=1e-12)
        assert reward == pytest.approx(info["score"] - previous, abs=1e-12)
        assert info["score"] >= previous
        previous = info["score"]
    rewarded = [i["stage_name"] for i, r in zip(episode["infos"], episode["rewards"],
                                                 strict=True) if r > 0]
    assert rewarded == [*NAMES[1:], "done"]  # one milestone per step, each once


@pytest.mark.parametrize("k", range(len(NAMES)), ids=NAMES)
def test_milestone_from_saved_state(episode: dict[str, Any], k: int) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"][NAMES[k]])
    previous = VALUES[NAMES[k - 1]] if k else 0.0
    assert u.task_state.reached == k and u.result.score == pytest.approx(previous)
    info = expert_until(u, k + 1)
    assert u.task_state.reached == k + 1
    assert info["score"] == pytest.approx(VALUES[NAMES[k]])
    assert info[f"rubric/{NAMES[k]}"] == pytest.approx(VALUES[NAMES[k]] - previous)


# -------------------------------------------------------------- tolerances
def _teleport(u: PupGoCarEnv, side: str, delta: np.ndarray) -> None:
    """Shift a gripper, its mocap target and what it holds by ``delta``."""
    quat = u.data.body(f"{side}/palm").xquat.copy()
    u.place_gripper(side, u.palm_pos(side) + delta, tuple(quat.tolist()))
    dof = int(u.model.jnt_dofadr[u.model.joint(f"{side}/free/").id])
    u.data.qvel[dof:dof + 6] = 0.0
    held = u.holding(side)
    if held is not None:
        body = u.data.body(held)
        set_free_pose(u.model, u.data, held, body.xpos + delta, body.xquat.copy())
    mujoco.mj_forward(u.model, u.data)


def _idle(u: PupGoCarEnv, steps: int, *, left: tuple[float, float] = (1.0, 0.0),
          right: tuple[float, float] = (-1.0, 0.0)) -> None:
    a = np.zeros(16)
    a[6], a[7] = left
    a[14], a[15] = right
    for _ in range(steps):
        u.step(a)


def _let_go_at(u: PupGoCarEnv, side: str, part: str, site: str, target: np.ndarray) -> None:
    """The hand lets go of ``part`` and moves away; the part rests with
    ``site`` at ``target`` (unsnapped: it may have snapped in a step ago)."""
    u.welds.deactivate(grasp_weld(side, part))
    (u.roof_snap if part == "roof" else u.tire_snap).release(u)
    _teleport(u, side, np.array([0.0, 0.0, 0.1]))
    set_site_pose(u.model, u.data, site, target, _site_quat(u, site))
    mujoco.mj_forward(u.model, u.data)


def _site_quat(u: PupGoCarEnv, site: str) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, u.data.site(site).xmat)
    return q


@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_roof_snaps_only_within_its_tolerance(episode: dict[str, Any], factor: float) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["insert_roof_screw"])
    expert_until(u, 2)  # placed, still held
    offset = np.array([factor * SNAP_TOLERANCE.pos, 0.0, 0.0])
    _let_go_at(u, "left", "roof", "roof_site", u.site_pos("roof_seat") + offset)
    _idle(u, 5, left=(-1.0, 0.0))
    assert u.roof_installed() is (factor < 1)
    assert u.result.score == pytest.approx(0.25 if factor < 1 else 0.10)


@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_roof_counts_as_placed_only_within_its_tolerance(episode: dict[str, Any],
                                                         factor: float) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["place_roof"])
    expert_until(u, 1)  # the roof is held
    offset = np.array([factor * PLACE_TOLERANCE.pos, 0.0, 0.0])
    _let_go_at(u, "left", "roof", "roof_site", u.site_pos("roof_seat") + offset)
    _idle(u, 3, left=(-1.0, 0.0))
    assert u.roof_placed() is (factor < 1)
    assert u.result.score == pytest.approx(0.10 if factor < 1 else 0.05)


@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_tire_snaps_only_within_its_tolerance(episode: dict[str, Any], factor: float) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["insert_tire"])
    offset = np.array([0.0, factor * SNAP_TOLERANCE.pos, 0.0])
    _let_go_at(u, "right", "tire", "tire_site", u.site_pos("tire_seat") + offset)
    _idle(u, 5, left=(-1.0, 0.0))
    assert u.tire_installed() is (factor < 1)
    assert u.result.score == pytest.approx(0.75 if factor < 1 else 0.60)
    assert u.task_state.failed_attempts == (0 if factor < 1 else 1)


@pytest.mark.parametrize(("milestone", "side", "head", "previous"), [
    ("drill_on_roof_screw", "left", "roof_screw_head", 0.30),
    ("drill_on_wheel_screw", "right", "wheel_screw_head", 0.80),
])
@pytest.mark.parametrize("factor", [0.5, 1.5])
def test_drill_turns_a_screw_only_within_its_tolerance(
        episode: dict[str, Any], milestone: str, side: str, head: str, previous: float,
        factor: float) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"][milestone])
    assert u.holding(side) == "drill"
    target = u.site_pos(head) + np.array([factor * DRILL_TOLERANCE.pos, 0.0, 0.001])
    _teleport(u, side, target - u.site_pos("drill_tip"))
    hold = (1.0, 1.0)  # grip, trigger
    _idle(u, 10, **{side: hold, ("right" if side == "left" else "left"): (-1.0, 0.0)})
    screw = u.roof_screw if side == "left" else u.wheel_screw
    turned = screw.tightness(u.model, u.data) > 1e-3
    assert turned is (factor < 1)
    expected = previous + 0.05 if factor < 1 else previous
    assert u.result.score == pytest.approx(expected)


def test_the_drill_counts_on_the_screw_without_contact(episode: dict[str, Any]) -> None:
    """ltbench's reading of the paper's "the drill tip contacts the screw"
    (the class docstring says why): the expert's tip 1 mm above the head,
    the bit touching nothing, earns the milestone."""
    u = _car(episode["env"])
    u.set_state(episode["saved"]["drill_on_roof_screw"])
    for _ in range(40):
        _, _, _, _, info = u.step(u.expert_action())
        assert not u.bit_touches("roof_screw")
        if info["stage_name"] == "tighten_roof_screw":
            break
    assert info["score"] == pytest.approx(0.35) and u.drill_on("roof_screw_head")


def test_takeover_outcomes_at_a_screw(episode: dict[str, Any]) -> None:
    """The aliased decision at a screw: drill on (not yet tight) or lift away
    (tight). Lifting before tight, or staying on once tight, is the wrong
    branch; a tip that stays on a loose screw without turning it is a motor
    failure."""
    u = _car(episode["env"])
    u.set_state(episode["saved"]["tighten_roof_screw"])
    u.begin_takeover()
    assert u.takeover_outcome("tighten_roof_screw", completed=False) == "motor_failure"
    assert u.takeover_outcome("tighten_roof_screw", completed=True) == "completed"
    _teleport(u, "left", np.array([0.0, 0.0, 0.03]))  # lifted 3 cm off the loose screw
    assert u.holding("left") == "drill"
    assert u.takeover_outcome("tighten_roof_screw", completed=False) == "wrong_branch"

    u.set_state(episode["saved"]["tighten_roof_screw"])
    for _ in range(300):  # drill on until tight, then stay there
        if u.task_state.reached > M["tighten_roof_screw"]:
            break
        _idle(u, 1, left=(1.0, 1.0))
    assert u.result.stage_name == "hand_drill_right" and u.drill_on("roof_screw_head")
    u.begin_takeover()
    assert u.takeover_outcome("hand_drill_right", completed=False) == "wrong_branch"


# ------------------------------------------------------------- rubric rules
def test_later_milestone_first_adds_nothing(episode: dict[str, Any]) -> None:
    """A screw tightened before the roof is in, or the drill picked before the
    roof: neither counts until the milestones before it are reached."""
    u = _car(episode["env"])
    u.set_state(episode["saved"]["insert_roof_screw"])
    u.roof_screw.set_tightness(u.model, u.data, 1.0)  # tight before it is inserted
    mujoco.mj_forward(u.model, u.data)
    info = expert_until(u, 3)
    assert info["score"] == pytest.approx(0.25) and info["stage_name"] == "pick_drill"
    info = expert_until(u, 6)  # pick, tip on the screw, then "tightened" counts
    assert info["score"] == pytest.approx(0.45)


def test_drill_held_before_the_roof_scores_nothing() -> None:
    env = _make()
    u = _car(env)
    env.reset(seed=1)
    grip = u.body_pos("drill") + np.array([-0.018, 0.0, 0.008 + 0.042])
    u.place_gripper("left", grip, (np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)))
    mujoco.mj_forward(u.model, u.data)
    _idle(u, 15, left=(1.0, 0.0))
    assert u.holding("left") == "drill"
    assert u.result.score == 0.0 and u.task_state.reached == 0
    env.close()


def test_second_failed_wheel_attempt_breaks_the_rule(episode: dict[str, Any]) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["insert_tire"])
    assert u.holding("right") == "tire"
    _teleport(u, "right", np.array([0.1, -0.1, 0.0]))
    _idle(u, 20, left=(-1.0, 0.0))  # drop it beside the car
    assert u.task_state.failed_attempts == 1 and u.result.broken is None
    assert u.result.score == pytest.approx(0.60)
    for _ in range(600):  # the expert picks it up again: the second attempt
        u.step(u.expert_action())
        if u.holding("right") == "tire":
            break
    assert u.holding("right") == "tire"
    a = np.zeros(16)
    a[14] = -1.0
    _, _, terminated, _, info = u.step(a)
    assert terminated and info["broken"] is not None and "two" in info["broken"]
    assert info["score"] == pytest.approx(0.60) and not info["success"]


# ------------------------------------------------------------ perturbations
def test_remove_roof_fires_after_the_roof_is_in_and_is_recovered() -> None:
    env = _make()
    u = _car(env)
    env.reset(seed=2, options={"perturbations": ["remove_roof"]})
    info: dict[str, Any] = {}
    for _ in range(1200):
        _, _, _, _, info = env.step(u.expert_action())
        if info["fired"] and info["fired"][0]["recovered"]:
            break
    fired = info["fired"]
    assert len(fired) == 1 and fired[0]["hook"] == "remove_roof"
    assert fired[0]["stage"] == "pick_drill" and fired[0]["undid_stage"]
    assert fired[0]["score_before"] == pytest.approx(0.25) and fired[0]["recovered"]
    assert u.roof_installed()
    env.close()


def test_remove_tire_undoes_the_wheel_and_the_expert_reinstalls_it(
        episode: dict[str, Any]) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["drill_on_wheel_screw"])
    assert u.tire_installed() and u.result.score == pytest.approx(0.80)
    assert remove_tire(u) and not u.tire_installed() and u.task_state.reached == 9
    assert u.wheel_screw_tightness() == 0.0
    info = expert_until(u, 11, limit=2000)
    assert u.tire_installed() and info["score"] == pytest.approx(0.80)


def test_hooks_do_nothing_when_nothing_is_installed() -> None:
    env = _make()
    u = _car(env)
    env.reset(seed=0)
    assert not remove_roof(u) and not remove_tire(u)
    assert u.task_state.reached == 0
    env.close()


# ----------------------------------------------------- aliasing and prefix
def _trajectory(episode: dict[str, Any]) -> Trajectory:
    """The fixture's episode as the audit sees it: one row per decision."""
    obs, infos, actions = episode["obs"][:-1], episode["infos"][:-1], episode["actions"]
    return Trajectory(
        task=PUP_GO_CAR.id, seed=0,
        features=np.stack([flatten_observation(o, with_hidden=False) for o in obs]),
        hidden=np.stack([np.asarray(o["hidden"], dtype=np.float64) for o in obs]),
        stage=np.array([i["stage"] for i in infos], dtype=np.int64),
        actions=np.stack(actions).astype(np.float64), stage_names=PupGoCarEnv.stage_names,
        instructions=tuple(str(o["instruction"]) for o in obs),
        chunk_steps=chunk_steps_for(30, 0.5),
    )


def test_audit_finds_both_screws_and_nothing_the_hidden_state_explains(
        episode: dict[str, Any]) -> None:
    """Without ``hidden`` the aliased points are the rest on each screw
    against the lift after it is tight; with it there are none: the
    expert's smooth motions alias nothing else."""
    trajectory = _trajectory(episode)
    plain = audit([trajectory], with_hidden=False)
    assert {"tighten_roof_screw|hand_drill_right",
            "tighten_wheel_screw|hand_drill_left"} <= set(plain["stage_pairs"])
    screws = {"drill_on_roof_screw", "tighten_roof_screw", "hand_drill_right",
              "drill_on_wheel_screw", "tighten_wheel_screw", "hand_drill_left"}
    assert all(set(key.split("|")) <= screws for key in plain["stage_pairs"])
    assert audit([trajectory], with_hidden=True)["aliased_decision_points"] == 0


def test_expert_speeds_up_gradually(episode: dict[str, Any]) -> None:
    """No jump to full speed (the old stop-and-go expert went from 2.5 cm/s
    to 12 cm/s in one step): an arm's speed grows by at most a start from
    rest plus one step of acceleration, and the expert does reach ``FAST``."""
    moves = np.stack(episode["actions"])[:, [[0, 1, 2], [8, 9, 10]]]  # (T, arm, 3)
    speed = np.linalg.norm(moves, axis=-1) * MAX_SPEED  # (T, arm) m/s
    assert np.diff(speed, axis=0).max() <= START_SPEED + ACCEL / 30 + 1e-9
    assert speed.max() == pytest.approx(FAST, abs=1e-6)


def test_tightened_screw_looks_like_an_inserted_one(episode: dict[str, Any]) -> None:
    u = _car(episode["env"])
    u.set_state(episode["saved"]["tighten_roof_screw"])
    expert_until(u, M["tighten_roof_screw"])
    for _ in range(10):  # the tip rests on the head, the screw turning
        u.step(u.expert_action())
    assert 0 < u.roof_screw_tightness() < 1
    assert u.task_state.reached == M["tighten_roof_screw"]
    loose = u.get_state()
    u.roof_screw.set_tightness(u.model, u.data, 0.5)
    obs_loose = u._observation()
    u.set_state(loose)
    u.roof_screw.set_tightness(u.model, u.data, 1.0)
    obs_tight = u._observation()
    np.testing.assert_array_equal(obs_loose["objects"], obs_tight["objects"])
    np.testing.assert_array_equal(obs_loose["proprio"], obs_tight["proprio"])
    assert obs_loose["hidden"][:2].tolist() == [0.5, 0.0]
    assert obs_tight["hidden"][:2].tolist() == [1.0, 1.0]


@pytest.mark.parametrize("stage", ["tighten_roof_screw", "tighten_wheel_screw"])
def test_expert_prefix_stops_just_before_the_aliased_point(stage: str) -> None:
    env = _make(obs_mode="privileged")
    u = _car(env)
    obs, info = env.reset(seed=4, options={"prefix": "expert", "until_stage": stage})
    assert info["stage_name"] == stage and obs["stage"] == u.stage_names.index(stage)
    assert len(u.prefix_trajectory["actions"]) == info["step"] > 0
    side = "left" if "roof" in stage else "right"
    assert u.holding(side) == "drill"
    expected = [0.0, 0.0, 0.0, 0.0] if side == "left" else [1.0, 1.0, 0.0, 0.0]
    np.testing.assert_allclose(obs["hidden"], expected, atol=1e-6)
    env.close()


def test_expert_takes_over_after_random_actions() -> None:
    env = _make()
    u = _car(env)
    env.reset(seed=7)
    rng = np.random.default_rng(7)
    for _ in range(200):
        env.step(rng.uniform(-1, 1, 16).astype(np.float32))
    info: dict[str, Any] = {}
    for _ in range(4000):
        _, _, terminated, truncated, info = env.step(u.expert_action())
        if terminated or truncated:
            break
    assert info["success"] and mujoco_warnings(u) == {}
    env.close()


def test_state_round_trip_repeats_the_future(episode: dict[str, Any]) -> None:
    u = _car(episode["env"])
    snapshot = episode["saved"]["flip_car"]
    runs = []
    for _ in range(2):
        obs = u.set_state(snapshot)
        for _ in range(40):
            obs, *_ = u.step(u.expert_action())
        runs.append(obs["proprio"].copy())
    np.testing.assert_array_equal(runs[0], runs[1])

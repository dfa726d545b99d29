"""GearBot-v1: every event from a saved state and its near-miss twin, the
rubric, the feeder, the aliasing of the two sides, the hidden lower face,
the perturbation, the expert prefix and the expert's take-over.

One noise-free expert episode (seed 0, at ``control_hz=10``: the events,
tolerances and aliasing do not depend on the control rate, and a step costs
a third) is run once per module; the state about a second before each
event is saved from it (``get_state``), and each event test starts there,
drives the expert to exactly that event and stops.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterator
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from task_helpers import expert_until, make_task, mujoco_warnings, unwrapped_as

import ltbench  # noqa: F401  (registers the other tasks)
from ltbench.core.types import CAMERAS
from ltbench.envs import gear_bot
from ltbench.envs.base import CAMERA_NAMES, grasp_weld
from ltbench.envs.gear_bot import (
    EVENTS,
    FLAT_TOLERANCE_DEG,
    JOYSTICK_ON_DEG,
    PART_ORDER,
    REST_Z,
    SNAP_TOLERANCE,
    GearBotEnv,
    reduce_flip,
    remove_wheel,
)
from ltbench.envs.parts import set_free_pose, set_site_pose
from ltbench.envs.scene import quat_mul
from ltbench.envs.specs import GEAR_BOT
from ltbench.envs.visibility import Visibility
from ltbench.evaluation.aliasing import (
    ACTION_THRESHOLD,
    FeatureLayout,
    Trajectory,
    audit,
    chunk_difference,
    chunk_steps_for,
    flatten_observation,
    match_features,
)

HZ = 10
LEAD_STEPS = HZ
"""The saved state lies this many control steps (1 s) before its event."""
ROW = {name: k for k, name in enumerate(GearBotEnv.object_names)}


def _make(**kwargs: Any) -> gym.Env[Any, Any]:
    return make_task(GEAR_BOT, **kwargs)


def _bot(env: gym.Env[Any, Any]) -> GearBotEnv:
    return unwrapped_as(env, GearBotEnv)


def _idle(u: GearBotEnv, steps: int, grip: float = -1.0) -> dict[str, Any]:
    a = np.zeros(16)
    a[6] = a[14] = grip
    info = u.result.info()
    for _ in range(steps):
        _, _, _, _, info = u.step(a)
    return info


@pytest.fixture(scope="module")
def episode() -> Iterator[dict[str, Any]]:
    """One expert episode: the saved states before each event and at the
    start of each stage, the step index of each event, the observations,
    infos and actions of every step, and where each part was presented."""
    env = _make(obs_mode="privileged", control_hz=HZ)
    u = _bot(env)
    obs, info = env.reset(seed=0)
    recent: deque[dict[str, Any]] = deque(maxlen=LEAD_STEPS + 1)
    saved: dict[str, dict[str, Any]] = {}
    starts: dict[str, dict[str, Any]] = {EVENTS[0]: u.get_state()}
    at: dict[str, int] = {}
    infos, rewards, obs_log, actions = [info], [0.0], [obs], []
    presented = [(u.loose_parts()[0], u.body_pos(u.loose_parts()[0]))]
    since = u.get_state()
    while True:
        recent.append(u.get_state())
        before, queue = u.task_state.reached, len(u.task_state.queue)
        actions.append(u.expert_action())
        obs, reward, terminated, truncated, info = env.step(actions[-1])
        infos.append(info)
        rewards.append(float(reward))
        obs_log.append(obs)
        if len(u.task_state.queue) < queue:
            part = PART_ORDER[len(PART_ORDER) - queue]
            presented.append((part, u.body_pos(part)))
        if u.task_state.reached > before:
            name = EVENTS[before]
            saved[name] = recent[0] if recent[0]["step_count"] >= since["step_count"] else since
            at[name] = len(infos) - 1
            since = u.get_state()
            if before + 1 < len(EVENTS):
                starts[EVENTS[before + 1]] = since
            recent.clear()
        if terminated or truncated:
            break
    yield {"env": env, "saved": saved, "starts": starts, "at": at, "infos": infos,
           "rewards": rewards, "obs": obs_log, "actions": actions, "presented": presented,
           "warnings": mujoco_warnings(u)}
    env.close()


# ------------------------------------------------------------ the episode
def test_expert_completes_in_about_five_minutes(episode: dict[str, Any]) -> None:
    last = episode["infos"][-1]
    assert last["success"] and last["score"] == pytest.approx(1.0)
    seconds = (len(episode["infos"]) - 1) / HZ
    assert 240 < seconds < 360 < GEAR_BOT.episode_seconds
    assert episode["warnings"] == {}
    assert last["stages"] == [*EVENTS[1:], "done"]


def test_rubric_parts_add_up_and_reward_is_score_change(episode: dict[str, Any]) -> None:
    previous = 0.0
    for info, reward in zip(episode["infos"], episode["rewards"], strict=True):
        parts = {k: v for k, v in info.items() if k.startswith("rubric/")}
        assert set(parts) == {f"rubric/{n}" for n in EVENTS}
        assert sum(parts.values()) == pytest.approx(info["score"], abs=1e-12)
        assert reward == pytest.approx(info["score"] - previous, abs=1e-12)
        assert info["score"] >= previous
        previous = info["score"]
    rewarded = [r for r in episode["rewards"] if r > 0]
    assert rewarded == pytest.approx([0.1] * 10)  # ten events, one step each


def test_feeder_presents_each_part_once_at_the_same_spot(episode: dict[str, Any]) -> None:
    presented = episode["presented"]
    assert [p for p, _ in presented] == list(PART_ORDER)
    spots = np.stack([pos for _, pos in presented])
    assert np.abs(spots - spots[0]).max() < 1e-3  # the same spot, the same height


# ---------------------------------------------------------- the events
@pytest.mark.parametrize("k", range(len(EVENTS)), ids=EVENTS)
def test_event_from_saved_state(episode: dict[str, Any], k: int) -> None:
    u = _bot(episode["env"])
    u.set_state(episode["saved"][EVENTS[k]])
    assert u.task_state.reached == k and u.result.score == pytest.approx(0.1 * k)
    info = expert_until(u, k + 1)
    assert u.task_state.reached == k + 1
    assert info["score"] == pytest.approx(0.1 * (k + 1))
    assert info[f"rubric/{EVENTS[k]}"] == pytest.approx(0.1)


def _let_go_at(u: GearBotEnv, side: str, part: str, site: str, target: np.ndarray) -> None:
    """The hand lets go of ``part`` and is lifted away; the part rests with
    ``site`` at ``target``, upright."""
    u.welds.deactivate(grasp_weld(side, part))
    q = u.data.body(f"{side}/palm").xquat.copy()
    u.place_gripper(side, u.palm_pos(side) + np.array([0.0, 0.0, 0.08]), tuple(q.tolist()))
    set_site_pose(u.model, u.data, site, target)
    mujoco.mj_forward(u.model, u.data)


PLACED = {"gear_a": ("left", "a_gear"), "wheel_a1": ("left", "a_wheel_1"),
          "wheel_a2": ("left", "a_wheel_2"), "gear_b": ("left", "b_gear"),
          "wheel_b1": ("left", "b_wheel_1"), "wheel_b2": ("left", "b_wheel_2"),
          "head": ("right", "")}


@pytest.mark.parametrize("factor", [0.5, 1.5])
@pytest.mark.parametrize("event", list(PLACED))
def test_part_snaps_only_within_its_tolerance(episode: dict[str, Any], event: str,
                                              factor: float) -> None:
    """Let go beside its socket: at half the tolerance the part snaps in and
    the event counts; at 1.5 times it adds nothing."""
    u = _bot(episode["env"])
    k = EVENTS.index(event)
    u.set_state(episode["saved"][event])
    side, socket = PLACED[event]
    for _ in range(200):  # until the part is held, over the chassis
        held = u.holding(side)
        if held is not None and abs(u.body_pos(held)[0] - u.body_pos("chassis")[0]) < 0.1:
            break
        u.step(u.expert_action())
    part = u.holding(side)
    assert part is not None
    gear = u.part_on("b_gear")
    site = u._lower_face(part)
    target = u.site_pos(u.gear_seat(gear) if event == "head" and gear else f"socket_{socket}")
    offset = np.array([factor * SNAP_TOLERANCE.pos, 0.0, 0.0005])
    _let_go_at(u, side, part, site, target + offset)
    _idle(u, 2 * HZ)
    assert u.task_state.reached == (k + 1 if factor < 1 else k)
    assert u.result.score == pytest.approx(0.1 * (k + 1 if factor < 1 else k))


def _move_chassis(u: GearBotEnv, pos: np.ndarray, quat: np.ndarray) -> None:
    """Put the chassis at a pose, at rest, its mounted parts moved with it."""
    old_pos, old_quat = u.body_pos("chassis"), u.data.body("chassis").xquat.copy()
    inverse = np.array([old_quat[0], -old_quat[1], -old_quat[2], -old_quat[3]])
    turn = quat_mul(quat, inverse)
    for part in u.task_state.installed.values():
        offset = np.empty(3)
        mujoco.mju_rotVecQuat(offset, u.body_pos(part) - old_pos, turn)
        set_free_pose(u.model, u.data, part, pos + offset,
                      quat_mul(turn, u.data.body(part).xquat.copy()))
    set_free_pose(u.model, u.data, "chassis", pos, quat)
    mujoco.mj_forward(u.model, u.data)


@pytest.mark.parametrize("factor", [0.5, 1.5])
@pytest.mark.parametrize("event", ["flip_1", "flip_2"])
def test_flip_counts_only_within_its_tolerance(episode: dict[str, Any], event: str,
                                               factor: float) -> None:
    """The chassis let go tilted by half (counts) or 1.5 times (nothing) the
    10-degree tolerance; gravity is off so that it stays tilted."""
    u = _bot(episode["env"])
    k = EVENTS.index(event)
    u.set_state(episode["saved"][event])
    u.welds.deactivate(grasp_weld("right", "chassis_handle"))
    u.place_gripper("right", (0.45, -0.25, REST_Z + 0.2))
    up = np.array([1.0, 0, 0, 0]) if event == "flip_1" else np.array([0.0, 1, 0, 0])
    tilt = np.empty(4)
    mujoco.mju_axisAngle2Quat(tilt, np.array([1.0, 0, 0]),
                              math.radians(factor * FLAT_TOLERANCE_DEG))
    layout = u.task_state.layout["chassis"]
    _move_chassis(u, np.array([*layout, REST_Z + 0.03]), quat_mul(tilt, up))
    gravity = u.model.opt.gravity.copy()
    u.model.opt.gravity[:] = 0.0
    try:
        _idle(u, 5)
    finally:
        u.model.opt.gravity[:] = gravity
    assert u.task_state.reached == (k + 1 if factor < 1 else k)
    assert u.result.score == pytest.approx(0.1 * (k + 1 if factor < 1 else k))


@pytest.mark.parametrize("factor", [1 / 1.5, 1.5])
def test_remote_drives_the_bot_only_past_its_threshold(
        episode: dict[str, Any], factor: float, monkeypatch: pytest.MonkeyPatch) -> None:
    """The expert pushes the joystick to 1.5 times its 20-degree threshold
    and holds it: the bot drives 8 cm and the event counts. Held at the
    threshold over 1.5, nothing moves and nothing counts."""
    monkeypatch.setattr(gear_bot, "PUSH_ANGLE_DEG", factor * JOYSTICK_ON_DEG)
    u = _bot(episode["env"])
    u.set_state(episode["starts"]["remote"])  # the head is on, the joystick untouched
    x0 = float(u.body_pos("chassis")[0])
    info: dict[str, Any] = {}
    pushed = 0
    for _ in range(30 * HZ):
        _, _, terminated, _, info = u.step(u.expert_action())
        pushed += u.joystick_angle_deg() > factor * JOYSTICK_ON_DEG - 2.0
        if terminated or pushed > 5 * HZ:
            break
    driven = x0 - float(u.body_pos("chassis")[0])
    if factor > 1:
        assert info["success"] and info["score"] == pytest.approx(1.0)
        assert driven >= 0.08
    else:
        assert pushed > 5 * HZ  # held pushed for 5 s
        assert u.task_state.reached == 9 and info["score"] == pytest.approx(0.9)
        assert abs(driven) < 0.002


def test_the_remote_counts_only_when_picked_up(episode: dict[str, Any],
                                               monkeypatch: pytest.MonkeyPatch) -> None:
    """The paper's robot picks the remote up and pushes the joystick. Pushed
    while the remote lies on the table, the bot drives but nothing counts."""
    monkeypatch.setattr(GearBotEnv, "_lift_remote", lambda self: self._park("right"))
    monkeypatch.setattr(GearBotEnv, "_remote_up", lambda self: True)
    u = _bot(episode["env"])
    u.set_state(episode["starts"]["remote"])
    x0 = float(u.body_pos("chassis")[0])
    info: dict[str, Any] = {}
    for _ in range(30 * HZ):
        _, _, terminated, _, info = u.step(u.expert_action())
        assert not terminated
    assert x0 - float(u.body_pos("chassis")[0]) >= 0.08  # it drove in that push
    assert u.holding("right") is None and not u.remote_lifted()
    assert info["score"] == pytest.approx(0.9) and info["rubric/remote"] == 0.0


def test_flip_2_counts_only_after_flip_1() -> None:
    """The chassis starts side B up and at rest, which is flip 2's condition:
    it is the second flip, so it counts only after the first."""
    env = _make(control_hz=HZ)
    try:
        env.reset(seed=0)
        u = _bot(env)
        assert u.side_up() == "b"
        info = _idle(u, 2 * HZ)
        assert u.chassis_at_rest() and info["score"] == 0.0 and info["rubric/flip_2"] == 0.0
    finally:
        env.close()


def test_the_score_adds_events_in_any_order_and_the_stage_stays_in_order(
        episode: dict[str, Any], monkeypatch: pytest.MonkeyPatch) -> None:
    """Turned over with one wheel of side A mounted, the chassis earns flip
    2's 0.1 beside the three events before it (the paper's "+0.1 for each",
    where an in-order prefix would stop at 0.3), and the stage, which the
    expert, the audit, the probe and takeovers follow, stays at wheel A2."""
    flip_2 = EVENTS.index("flip_2")
    right_plan = GearBotEnv._right_plan
    monkeypatch.setattr(GearBotEnv, "_right_plan", lambda self, n: right_plan(self, flip_2))
    monkeypatch.setattr(GearBotEnv, "_left_plan", lambda self, n: self._park("left"))
    u = _bot(episode["env"])
    u.set_state(episode["starts"]["wheel_a2"])  # flip 1, gear A and wheel A1 done
    info = u.result.info()
    for _ in range(60 * HZ):
        _, _, _, _, info = u.step(u.expert_action())
        if info["rubric/flip_2"]:
            break
    assert u.side_up() == "b" and u.wheels_on("a") == 1
    assert info["score"] == pytest.approx(0.4) and info["rubric/wheel_a2"] == 0.0
    assert info["stage_name"] == "wheel_a2" and u.task_state.reached == 3
    assert not info["success"]


# ------------------------------------------------------------- aliasing
def _obs_at(episode: dict[str, Any], event: str, after_s: float = 0.0) -> dict[str, Any]:
    return dict(episode["obs"][episode["at"][event] + round(after_s * HZ)])


def _layout() -> FeatureLayout:
    return FeatureLayout(n_arms=2, n_objects=len(GearBotEnv.object_names), n_hidden=0)


@pytest.mark.parametrize("after_s", [0.0, 2.0, 6.0])
def test_after_flip_2_looks_as_after_flip_1(episode: dict[str, Any], after_s: float) -> None:
    a = flatten_observation(_obs_at(episode, "flip_1", after_s), with_hidden=False)
    b = flatten_observation(_obs_at(episode, "flip_2", after_s), with_hidden=False)
    assert bool(match_features(a, b, _layout()).match)
    if after_s > 0:  # settled (at the event it has just been let go): the same pose
        chassis = slice(18 + 8 * ROW["chassis"], 18 + 8 * ROW["chassis"] + 8)
        np.testing.assert_allclose(a[chassis], b[chassis], atol=2e-3)
    hidden_a = _obs_at(episode, "flip_1", after_s)["hidden"]
    hidden_b = _obs_at(episode, "flip_2", after_s)["hidden"]
    assert hidden_a[10] == 1.0 and hidden_b[10] == 0.0  # side A up, then side B


def test_after_wheel_b2_looks_as_after_a2_but_the_expert_differs(
        episode: dict[str, Any]) -> None:
    """The observations right after the last wheel of each side match; the
    expert's next half second differs by more than the audit's threshold
    (the right hand sets off to the handle, or the opposite way to the head)."""
    i, j = episode["at"]["wheel_a2"], episode["at"]["wheel_b2"]
    a = flatten_observation(episode["obs"][i], with_hidden=False)
    b = flatten_observation(episode["obs"][j], with_hidden=False)
    assert bool(match_features(a, b, _layout()).match)
    steps = chunk_steps_for(HZ, 0.5)
    acts = np.stack(episode["actions"])
    chunk_a, chunk_b = acts[i: i + steps], acts[j: j + steps]
    assert float(chunk_difference(chunk_a, chunk_b)) > ACTION_THRESHOLD
    # the next events: a flip after A2 (the right hand), the head after B2
    assert episode["infos"][i]["stage_name"] == "flip_2"
    assert episode["infos"][j]["stage_name"] == "head"


def test_takeover_outcomes_after_the_last_wheel_of_a_side(episode: dict[str, Any]) -> None:
    """After A2 the expert flips, after B2 it fetches the head: carrying the
    head off at ``flip_2``, or turning the chassis over at ``head``, is the
    wrong branch; standing still is a motor failure."""
    u = _bot(episode["env"])
    u.set_state(episode["starts"]["flip_2"])
    u.begin_takeover()
    _idle(u, 3)
    assert u.takeover_outcome("flip_2", completed=False) == "motor_failure"
    set_free_pose(u.model, u.data, "head", u.body_pos("head") + np.array([0.05, 0.0, 0.0]))
    mujoco.mj_forward(u.model, u.data)
    assert u.takeover_outcome("flip_2", completed=False) == "wrong_branch"

    u.set_state(episode["starts"]["head"])
    u.begin_takeover()
    assert u.takeover_outcome("head", completed=False) == "motor_failure"
    flipped = quat_mul(np.array([0.0, 1.0, 0.0, 0.0]), u.data.body("chassis").xquat.copy())
    set_free_pose(u.model, u.data, "chassis", u.body_pos("chassis"), flipped)
    mujoco.mj_forward(u.model, u.data)
    assert u.takeover_outcome("head", completed=False) == "wrong_branch"
    assert u.takeover_outcome("head", completed=True) == "completed"


def test_lower_face_is_hidden_from_every_camera(episode: dict[str, Any]) -> None:
    """After flip 2 side A's gear and wheels are under the chassis: no
    camera sees them, and they have no row; the upper face's rows are empty."""
    u = _bot(episode["env"])
    u.set_state(episode["saved"]["gear_b"])
    assert u.side_up() == "b"
    below = [u.part_on(f"a_{slot}") for slot in ("gear", "wheel_1", "wheel_2")]
    assert None not in below
    cams = [CAMERA_NAMES[c] for c in CAMERAS]
    vis = Visibility(u.model, cams, [u.model.body(str(p)).id for p in below])
    assert not vis.visible(u.data, np.stack([u.body_pos(str(p)) for p in below])).any()
    obs = u._observation()
    for role in ("top_gear", "top_wheel_1", "top_wheel_2"):
        assert obs["objects"][ROW[role]].tolist() == [0.0] * 8
    assert obs["objects"][ROW["chassis"], 7] == 1.0


def test_chassis_orientation_is_reported_modulo_the_flip() -> None:
    rng = np.random.default_rng(0)
    flip = np.array([0.0, 1.0, 0.0, 0.0])
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        np.testing.assert_allclose(reduce_flip(q), reduce_flip(quat_mul(q, flip)), atol=1e-12)
    np.testing.assert_allclose(reduce_flip(flip), [1, 0, 0, 0], atol=1e-12)


def _trajectory(episode: dict[str, Any]) -> Trajectory:
    obs, infos, actions = episode["obs"][:-1], episode["infos"][:-1], episode["actions"]
    return Trajectory(
        task=GEAR_BOT.id, seed=0,
        features=np.stack([flatten_observation(o, with_hidden=False) for o in obs]),
        hidden=np.stack([np.asarray(o["hidden"], dtype=np.float64) for o in obs]),
        stage=np.array([i["stage"] for i in infos], dtype=np.int64),
        actions=np.stack(actions).astype(np.float64), stage_names=GearBotEnv.stage_names,
        instructions=tuple(str(o["instruction"]) for o in obs),
        chunk_steps=chunk_steps_for(HZ, 0.5),
    )


def test_audit_finds_the_side_decision_and_nothing_hidden_explains(
        episode: dict[str, Any]) -> None:
    trajectory = _trajectory(episode)
    plain = audit([trajectory], with_hidden=False)
    assert plain["stage_pairs"].get("flip_2|head", 0) > 0
    assert audit([trajectory], with_hidden=True)["aliased_decision_points"] == 0


# ---------------------------------------------------------- perturbation
def test_remove_wheel_returns_it_to_the_feeder_and_the_expert_remounts_it(
        episode: dict[str, Any]) -> None:
    u = _bot(episode["env"])
    u.set_state(episode["saved"]["wheel_a2"])
    assert u.wheels_on("a") == 1 and u.result.score == pytest.approx(0.3)
    wheel = u.part_on("a_wheel_1")
    assert remove_wheel(u)
    assert u.wheels_on("a") == 0 and u.task_state.reached == 2
    assert u.task_state.queue[0] == wheel
    info = expert_until(u, 4, limit=2000)
    assert info["score"] == pytest.approx(0.4) and u.wheels_on("a") == 2


def test_remove_wheel_does_nothing_without_a_wheel() -> None:
    env = _make(control_hz=HZ)
    u = _bot(env)
    env.reset(seed=0)
    assert not remove_wheel(u)
    assert u.task_state.reached == 0 and len(u.task_state.queue) == 5
    env.close()


def test_remove_wheel_fires_on_its_default_schedule(episode: dict[str, Any]) -> None:
    u = _bot(episode["env"])
    u.set_state(episode["saved"]["wheel_a1"])
    u._perturb = type(u._perturb)([GearBotEnv.hooks["remove_wheel"].default], HZ)
    u.stages_reached = [s for s in u.stages_reached if s != "wheel_a2"]
    info: dict[str, Any] = {}
    for _ in range(2000):
        _, _, _, _, info = u.step(u.expert_action())
        if info["fired"] and info["fired"][0]["recovered"]:
            break
    fired = info["fired"]
    assert len(fired) == 1 and fired[0]["hook"] == "remove_wheel"
    assert fired[0]["stage"] == "wheel_a2" and fired[0]["undid_stage"]
    assert fired[0]["score_before"] == pytest.approx(0.3) and fired[0]["recovered"]


# ------------------------------------------------------- prefix, take-over
@pytest.mark.parametrize("stage", ["gear_a", "flip_2"])
def test_expert_prefix_stops_just_before_the_aliased_point(stage: str) -> None:
    env = _make(obs_mode="privileged", control_hz=HZ)
    u = _bot(env)
    obs, info = env.reset(seed=4, options={"prefix": "expert", "until_stage": stage})
    assert info["stage_name"] == stage and obs["stage"] == u.stage_names.index(stage)
    assert len(u.prefix_trajectory["actions"]) == info["step"] > 0
    done = EVENTS.index(stage)
    np.testing.assert_array_equal(obs["hidden"][:10], [float(k < done) for k in range(10)])
    env.close()


def test_expert_takes_over_after_random_actions(episode: dict[str, Any]) -> None:
    u = _bot(episode["env"])
    u.set_state(episode["saved"]["gear_b"])
    rng = np.random.default_rng(7)
    for _ in range(3 * HZ):
        u.step(rng.uniform(-1, 1, 16).astype(np.float32))
    info = expert_until(u, EVENTS.index("wheel_b1") + 1, limit=3000)
    assert info["score"] >= 0.6 - 1e-9 and mujoco_warnings(u) == {}


def test_state_round_trip_repeats_the_future(episode: dict[str, Any]) -> None:
    u = _bot(episode["env"])
    snapshot = episode["saved"]["flip_2"]
    runs = []
    for _ in range(2):
        obs = u.set_state(snapshot)
        for _ in range(20):
            obs, *_ = u.step(u.expert_action())
        runs.append((obs["proprio"].copy(), obs["objects"].copy()))
    np.testing.assert_array_equal(runs[0][0], runs[1][0])
    np.testing.assert_array_equal(runs[0][1], runs[1][1])

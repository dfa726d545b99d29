"""Relay-v0: its rubric, stages, hidden state, expert, prefix and perturbation."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import ltbench
from ltbench.envs.base import MAX_SPEED
from ltbench.envs.relay import COMMAND_DEPTH, HOVER, PAD_TOP, RelayEnv
from ltbench.envs.scene import TIP_BELOW_PALM

TASK = "ltbench/Relay-v0"
STAGES = ("tap_a", "tap_b", "tap_a_again", "press_button", "done")
HOVER_Z = PAD_TOP + HOVER + TIP_BELOW_PALM
PRESS_Z = PAD_TOP - COMMAND_DEPTH + TIP_BELOW_PALM
PUSH_DELAY_S = 0.5


def _make(**kwargs: Any) -> gym.Env[Any, Any]:
    return ltbench.make(TASK, **kwargs)


def _relay(env: gym.Env[Any, Any]) -> RelayEnv:
    u = env.unwrapped
    assert isinstance(u, RelayEnv)
    return u


def _expert_episode(env: gym.Env[Any, Any], seed: int,
                    options: dict[str, Any] | None = None) -> list[dict[str, Any]]:
    """Run the expert to the end; one record per step (the reset's first)."""
    u = _relay(env)
    obs, info = env.reset(seed=seed, options=options)
    records = [{"obs": obs, "info": info, "reward": 0.0, "mocap": u.mocap_pos("right")}]
    while True:
        obs, reward, terminated, truncated, info = env.step(u.expert_action())
        records.append({"obs": obs, "info": info, "reward": reward,
                        "mocap": u.mocap_pos("right"), "terminated": terminated})
        if terminated or truncated:
            return records


class Tapper:
    """A scripted controller for the right gripper: rise, travel at hover
    height, go straight down onto a target and back up."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        self.env, self.u = env, _relay(env)

    def _go(self, goal: np.ndarray) -> tuple[bool, dict[str, Any]]:
        step = MAX_SPEED / self.u.control_hz
        info: dict[str, Any] = {}
        for _ in range(400):
            delta = goal - self.u.mocap_pos("right")
            if np.linalg.norm(delta) < 1e-5:
                return False, info
            action = np.zeros(16, np.float32)
            action[14] = 1.0  # fingers closed, as the expert keeps them
            action[8:11] = np.clip(delta / step, -1, 1)
            _, _, terminated, truncated, info = self.env.step(action)
            if terminated or truncated:
                return True, info
        raise AssertionError(f"did not reach {goal}")

    def tap(self, target: str) -> tuple[bool, dict[str, Any]]:
        """Tap ``target``; returns (episode ended, last info)."""
        xy = self.u.target_xy(target)
        p = self.u.mocap_pos("right")
        info: dict[str, Any] = {}
        for goal in ((p[0], p[1], HOVER_Z), (*xy, HOVER_Z), (*xy, PRESS_Z), (*xy, HOVER_Z)):
            done, info = self._go(np.array(goal))
            if done:
                return True, info
        return False, info


# ----------------------------------------------------------------- the expert
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_expert_succeeds(seed: int) -> None:
    env = _make()
    records = _expert_episode(env, seed)
    last = records[-1]
    assert last["terminated"] and last["info"]["success"]
    assert last["info"]["score"] == 1.0 and last["info"]["broken"] is None
    seconds = (len(records) - 1) / _relay(env).control_hz
    assert 12 < seconds < 26  # "expert episodes of about 20 s"


def test_rubric_parts_add_up_and_reward_is_score_change() -> None:
    env = _make()
    previous = 0.0
    records = _expert_episode(env, seed=4)
    for r in records:
        info = r["info"]
        parts = {k: v for k, v in info.items() if k.startswith("rubric/")}
        assert set(parts) == {f"rubric/{s}" for s in STAGES[:4]}
        assert sum(parts.values()) == pytest.approx(info["score"], abs=1e-12)
        assert r["reward"] == pytest.approx(info["score"] - previous, abs=1e-12)
        assert 0.0 <= info["score"] <= 1.0 and info["score"] >= previous
        previous = info["score"]
    assert sum(r["reward"] for r in records) == pytest.approx(1.0)
    rewarded = [r["info"]["stage_name"] for r in records if r["reward"] > 0]
    assert rewarded == list(STAGES[1:])  # +0.25 exactly when each event is done
    assert all(r["reward"] in (0.0, 0.25) for r in records)


def test_stages_progress_in_order() -> None:
    env = _make(obs_mode="privileged")
    records = _expert_episode(env, seed=5)
    assert tuple(_relay(env).stage_names) == STAGES
    stages = [r["info"]["stage"] for r in records]
    assert stages == sorted(stages)
    assert sorted(set(stages)) == list(range(len(STAGES)))
    for r in records:
        info = r["info"]
        assert info["stage_name"] == STAGES[info["stage"]]
        assert r["obs"]["stage"] == info["stage"]
        assert info["stages"] == list(STAGES[1: info["stage"] + 1])
    assert records[-1]["info"]["stages"] == ["tap_b", "tap_a_again", "press_button", "done"]


def test_privileged_hidden_flags() -> None:
    env = _make(obs_mode="privileged")
    for r in _expert_episode(env, seed=6):
        k = r["info"]["stage"]
        np.testing.assert_array_equal(r["obs"]["hidden"], [float(i < k) for i in range(4)])
    state = _make(obs_mode="state")
    obs, _ = state.reset(seed=6)
    assert "hidden" not in obs and "stage" not in obs


# ------------------------------------------------------------ rules and ends
def test_wrong_tap_breaks_the_episode() -> None:
    env = _make()
    env.reset(seed=0)
    ended, info = Tapper(env).tap("pad_b")
    assert ended
    assert info["broken"] is not None and "pad_b" in info["broken"]
    assert info["score"] == 0.0 and not info["success"]
    assert info["stage_name"] == "tap_a"


def test_early_button_press_breaks_the_episode_after_tap_a() -> None:
    env = _make()
    _, info = env.reset(seed=1, options={"prefix": "expert", "until_stage": "tap_b"})
    assert info["score"] == 0.25
    ended, info = Tapper(env).tap("button")
    assert ended
    assert info["broken"] is not None and "button" in info["broken"]
    assert info["score"] == 0.25 and not info["success"]


def test_scripted_tapper_completes_the_task() -> None:
    """The test's own controller is sound: in the right order it succeeds."""
    env = _make()
    env.reset(seed=2)
    tapper = Tapper(env)
    for target in ("pad_a", "pad_b", "pad_a"):
        ended, info = tapper.tap(target)
        assert not ended and info["broken"] is None
    ended, info = tapper.tap("button")
    assert ended and info["success"] and info["score"] == 1.0


# --------------------------------------------------------------- expert prefix
def test_expert_prefix_reaches_the_aliased_point() -> None:
    env = _make(obs_mode="privileged")
    u = _relay(env)
    for seed in (0, 1):
        first, info_b = env.reset(seed=seed, options={"prefix": "expert", "until_stage": "tap_b"})
        assert info_b["stage_name"] == "tap_b" and first["stage"] == 1
        assert len(u.prefix_trajectory["actions"]) == info_b["step"] > 0
        palm = first["proprio"][1, :3]
        np.testing.assert_allclose(palm[:2], u.target_xy("pad_a"), atol=0.005)
        assert palm[2] - TIP_BELOW_PALM == pytest.approx(PAD_TOP, abs=0.01)

        second, info_p = env.reset(seed=seed,
                                   options={"prefix": "expert", "until_stage": "press_button"})
        assert info_p["stage_name"] == "press_button" and second["stage"] == 3
        assert info_p["step"] > info_b["step"]
        # the aliasing: the same place and pose, a different stage
        np.testing.assert_allclose(second["proprio"], first["proprio"], atol=1e-4)
        assert not np.array_equal(second["hidden"], first["hidden"])


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_aliased_point_observations_match(seed: int) -> None:
    """At the two aliased decision points the whole observation matches (the
    audit's rule: positions within 5 mm, identical ``visible`` flags)."""
    env = _make()
    obs = [env.reset(seed=seed, options={"prefix": "expert", "until_stage": stage})[0]
           for stage in ("tap_b", "press_button")]
    np.testing.assert_array_equal(obs[0]["objects"][:, 7], obs[1]["objects"][:, 7],
                                  err_msg="visible flags (pad_a, pad_b, button)")
    np.testing.assert_allclose(obs[0]["objects"], obs[1]["objects"], atol=0.005)
    np.testing.assert_allclose(obs[0]["proprio"], obs[1]["proprio"], atol=0.005)


@pytest.mark.parametrize("until", ["tap_c", 9, -1, None])
def test_bad_until_stage_raises(until: Any) -> None:
    env = _make()
    match = "unknown stage 'tap_c'.*Valid" if until == "tap_c" else "until_stage"
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"prefix": "expert", "until_stage": until})


def test_bad_prefix_raises() -> None:
    with pytest.raises(ValueError, match="prefix"):
        _make().reset(seed=0, options={"prefix": "human", "until_stage": "tap_b"})


# ---------------------------------------------------------------- perturbation
@pytest.mark.parametrize("where", ["options", "constructor"])
def test_push_gripper_default_schedule(where: str) -> None:
    if where == "options":
        env, options = _make(), {"perturbations": ["push_gripper"]}
    else:
        env, options = _make(perturbations=["push_gripper"]), None
    records = _expert_episode(env, seed=0, options=options)
    last = records[-1]["info"]
    assert last["success"]
    assert len(last["fired"]) == 1
    fired = last["fired"][0]
    begins = next(i for i, r in enumerate(records) if r["info"]["stage_name"] == "tap_a_again")
    assert fired["hook"] == "push_gripper" and fired["stage"] == "tap_a_again"
    assert fired["recovered"] is True and fired["recovered_step"] > fired["step"]
    # the documented delay: 0.5 s after the stage begins
    assert fired["step"] == begins + round(PUSH_DELAY_S * _relay(env).control_hz)
    # the target jumped 6 cm sideways (plus at most one expert step)
    jump = records[fired["step"]]["mocap"] - records[fired["step"] - 1]["mocap"]
    assert np.linalg.norm(jump[:2]) == pytest.approx(0.06, abs=0.004)
    assert all(not r["info"]["fired"] for r in records[: fired["step"]])


def test_push_gripper_at_step() -> None:
    env = _make()
    u = _relay(env)
    env.reset(seed=0, options={"perturbations": [{"hook": "push_gripper", "at_step": 5}]})
    for step in range(1, 8):
        _, _, _, _, info = env.step(u.expert_action())
        assert len(info["fired"]) == (step >= 5)
    fired = info["fired"][0]
    assert fired["step"] == 5 and fired["stage"] == "tap_a" and fired["hook"] == "push_gripper"
    assert fired["recovered"] is False


# ------------------------------------------------------------- saved states
def _continue(env: gym.Env[Any, Any], n: int) -> list[dict[str, Any]]:
    u = _relay(env)
    out = []
    for _ in range(n):
        obs, reward, terminated, truncated, info = env.step(u.expert_action())
        out.append({"obs": obs, "reward": reward, "score": info["score"],
                    "stage": info["stage"], "fired": info["fired"]})
        if terminated or truncated:
            break
    return out


def _assert_same_rollout(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        for key in x["obs"]:
            if isinstance(x["obs"][key], np.ndarray):
                np.testing.assert_array_equal(x["obs"][key], y["obs"][key], err_msg=key)
            else:
                assert x["obs"][key] == y["obs"][key]
        assert (x["reward"], x["score"], x["stage"], x["fired"]) == (
            y["reward"], y["score"], y["stage"], y["fired"])


def test_get_state_set_state_round_trip() -> None:
    env = _make(obs_mode="privileged")
    u = _relay(env)
    env.reset(seed=3)
    _continue(env, 200)
    snapshot, here = u.get_state(), u._observation()
    first = _continue(env, 150)
    restored = u.set_state(snapshot)
    for key in here:
        np.testing.assert_array_equal(np.asarray(restored[key]), np.asarray(here[key]))
    _assert_same_rollout(first, _continue(env, 150))
    # and in another environment, mid-way through a different episode
    other = _make(obs_mode="privileged")
    other.reset(seed=99)
    _relay(other).set_state(snapshot)
    _assert_same_rollout(first, _continue(other, 150))


def test_set_state_replays_a_pending_perturbation() -> None:
    """The snapshot holds the random stream too: a push that fires after the
    restore goes the same way as the one that fired before it."""
    env = _make(obs_mode="privileged", perturbations=["push_gripper"])
    u = _relay(env)
    env.reset(seed=0)
    _continue(env, 200)  # the push fires later (about step 280)
    snapshot = u.get_state()
    first = _continue(env, 200)
    assert first[-1]["fired"], "the push should have fired in the continuation"
    u.set_state(snapshot)
    _assert_same_rollout(first, _continue(env, 200))


# ------------------------------------------------------------------ takeover
def _takeover(seed: int, random_steps: int = 100) -> dict[str, Any]:
    env = _make()
    u = _relay(env)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    info: dict[str, Any] = {}
    for _ in range(random_steps):
        _, _, terminated, truncated, info = env.step(rng.uniform(-1, 1, 16).astype(np.float32))
        if terminated or truncated:
            return info
    while True:
        _, _, terminated, truncated, info = env.step(u.expert_action())
        if terminated or truncated:
            return info


def test_expert_takes_over_after_random_actions() -> None:
    """DAgger needs the expert to finish from states a policy wandered into."""
    results = [_takeover(seed) for seed in range(10)]
    succeeded = sum(bool(r["success"]) for r in results)
    print(f"expert takeover after 100 random actions: {succeeded}/10 succeeded")
    assert succeeded >= 8, [(r["stage_name"], r["broken"]) for r in results]


def test_expert_takes_over_from_a_rotated_gripper() -> None:
    """Random actions also turn the gripper; the expert must undo that (with
    the fingers tilted the tap is too shallow to count)."""
    env = _make()
    u = _relay(env)
    env.reset(seed=5)
    turn = np.zeros(16, np.float32)
    turn[11:14] = (1.0, -1.0, 0.6)  # right droll, dpitch, dyaw: about 45 degrees in all
    for _ in range(10):
        env.step(turn)
    info: dict[str, Any] = {}
    for _ in range(900):
        _, _, terminated, truncated, info = env.step(u.expert_action())
        if terminated or truncated:
            break
    assert info["success"], (info["stage_name"], info["step"])

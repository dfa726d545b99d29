"""The environment contract (DESIGN 3.5, 10), checked on every registered task.

Every test takes the ``task_id`` fixture (conftest), so a new task is held to
the same contract the moment it is registered.
"""

from __future__ import annotations

import copy
import re
import warnings
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import ltbench
from ltbench.core.registry import task_spec
from ltbench.core.types import ACTION_DIM, OBS_MODES
from ltbench.core.wrappers import FlattenForSB3, instruction_bag
from ltbench.envs.base import MAX_SPEED

SOAK_STEPS = 10_000
SOAK_EPISODE_STEPS = SOAK_STEPS // 2
"""The soak resets after this many steps at the latest, so that a task with a
longer time limit (Gear Bot's is 13,500 steps) is reset too."""
FINGERS_CROSSED = 0.01
"""A finger opening below minus this (metres) means the fingers passed through each other."""


def _make(task_id: str, **kwargs: Any) -> gym.Env[Any, Any]:
    return ltbench.make(task_id, **kwargs)


def _assert_obs_equal(a: dict[str, Any], b: dict[str, Any]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        if isinstance(a[key], str):
            assert a[key] == b[key], key
        else:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)


def _arrays(obs: dict[str, Any]) -> list[np.ndarray]:
    return [v for v in obs.values() if isinstance(v, np.ndarray)]


def _valid_pattern(valid: Any) -> str:
    """The end of an UnknownNameError message: every valid name, sorted."""
    return re.escape("Valid: " + ", ".join(sorted(valid)))


# ------------------------------------------------------------------ checkers
@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_gymnasium_check_env(task_id: str, obs_mode: str) -> None:
    env = _make(task_id, obs_mode=obs_mode)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)  # gymnasium's logger.warn
            env.unwrapped.action_space.seed(0)
            check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_sb3_check_env_through_flatten_wrapper(task_id: str, obs_mode: str) -> None:
    env = FlattenForSB3(_make(task_id, obs_mode=obs_mode))
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", UserWarning)
            env.action_space.seed(0)
            sb3_check_env(env, warn=True)
        obs, _ = env.reset(seed=0)
        state = obs["state"] if isinstance(obs, dict) else obs
        space = env.observation_space
        state_space = space["state"] if isinstance(space, gym.spaces.Dict) else space
        assert state.dtype == np.float32 and state.shape == state_space.shape
        assert isinstance(space, gym.spaces.Dict) == ("rgb" in obs_mode)
    finally:
        env.close()


def test_flatten_wrapper_layout(task_id: str) -> None:
    """Each block of the flat vector is the documented transform of its key."""
    env = _make(task_id, obs_mode="privileged")
    flat = FlattenForSB3(env)
    try:
        raw, _ = env.reset(seed=3)
        vec = flat.flatten_state(raw)
        lay = flat.state_layout
        assert list(lay) == ["proprio", "objects", "phase", "instruction", "hidden", "stage"]
        assert lay["stage"].stop == vec.size
        np.testing.assert_array_equal(vec[lay["proprio"]], raw["proprio"].ravel().astype("f4"))
        np.testing.assert_array_equal(vec[lay["objects"]], raw["objects"].ravel().astype("f4"))
        np.testing.assert_array_equal(vec[lay["hidden"]], raw["hidden"].astype("f4"))
        assert vec[lay["phase"]].tolist() == [float(raw["phase"] == i) for i in range(2)]
        stage = vec[lay["stage"]]
        assert stage.sum() == 1 and int(np.argmax(stage)) == raw["stage"]
        bag = vec[lay["instruction"]]
        np.testing.assert_array_equal(bag, instruction_bag(raw["instruction"]))
        assert bag.sum() == len(re.findall(r"[a-z0-9]+", raw["instruction"].lower()))
    finally:
        env.close()


def test_instruction_bag_is_stable() -> None:
    """crc32 buckets, not Python's salted hash: fixed values across processes."""
    bag = instruction_bag("Tap pad A, then pad B")
    assert bag.shape == (32,) and bag.dtype == np.float32
    # zlib.crc32 of each lower-cased word, mod 32: constants of the format
    expected = np.zeros(32, np.float32)
    expected[[4, 5, 3, 18, 25]] = [1, 2, 1, 1, 1]  # tap, pad (twice), a, then, b
    np.testing.assert_array_equal(bag, expected)


# --------------------------------------------------------------- observations
@pytest.mark.parametrize("obs_mode", OBS_MODES)
def test_observations_are_new_arrays(task_id: str, obs_mode: str) -> None:
    env, twin = _make(task_id, obs_mode=obs_mode), _make(task_id, obs_mode=obs_mode)
    rng = np.random.default_rng(0)
    try:
        obs, _ = env.reset(seed=5)
        twin.reset(seed=5)
        for _ in range(3):
            action = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            kept = copy.deepcopy(obs)
            new, *_ = env.step(action)
            twin_obs, *_ = twin.step(action)
            _assert_obs_equal(obs, kept)  # stepping did not write into the old one
            for a in _arrays(new):
                assert not any(np.shares_memory(a, b) for b in _arrays(obs))
            _assert_obs_equal(new, twin_obs)
            for a in _arrays(new):  # vandalise: the env must not notice
                a[...] = 0 if a.dtype == np.uint8 else -1e6
            obs = new
        final, *_ = env.step(np.zeros(ACTION_DIM, np.float32))
        twin_final, *_ = twin.step(np.zeros(ACTION_DIM, np.float32))
        _assert_obs_equal(final, twin_final)
        np.testing.assert_array_equal(env.unwrapped.data.qpos, twin.unwrapped.data.qpos)
    finally:
        env.close()
        twin.close()


# ------------------------------------------------------------------ rendering
def test_render_rgb_array(task_id: str) -> None:
    env = _make(task_id, render_mode="rgb_array")
    try:
        env.reset(seed=0)
        frame = env.render()
        assert isinstance(frame, np.ndarray)
        h, w = env.unwrapped.render_size
        assert frame.shape == (h, w, 3) and frame.dtype == np.uint8
        assert frame.min() != frame.max()
        assert len(np.unique(frame.reshape(-1, 3), axis=0)) > 10
        again = env.render()
        frame[...] = 0
        assert again.min() != again.max()  # a new array each call
    finally:
        env.close()


def test_record_video(task_id: str, tmp_path: Any) -> None:
    spec = task_spec(task_id)
    env = gym.make(spec.id, render_mode="rgb_array", max_episode_steps=12)
    folder = tmp_path / "videos"
    env = gym.wrappers.RecordVideo(env, str(folder), episode_trigger=lambda _: True,
                                   disable_logger=True)
    try:
        env.reset(seed=0)
        truncated = terminated = False
        while not (terminated or truncated):
            _, _, terminated, truncated, _ = env.step(np.zeros(ACTION_DIM, np.float32))
    finally:
        env.close()
    videos = list(folder.glob("*.mp4"))
    assert len(videos) == 1, list(folder.iterdir())
    assert videos[0].stat().st_size > 1000


# ------------------------------------------------------------------ bad input
def test_non_finite_action_names_the_indices(task_id: str) -> None:
    env = _make(task_id)
    try:
        env.reset(seed=0)
        action = np.zeros(ACTION_DIM, np.float32)
        action[3], action[9] = np.nan, np.inf
        with pytest.raises(ValueError, match=re.escape("[3, 9]")):
            env.step(action)
        action = np.zeros(ACTION_DIM, np.float32)
        action[15] = -np.inf
        with pytest.raises(ValueError, match=re.escape("[15]")):
            env.step(action)
    finally:
        env.close()


def test_huge_finite_actions_are_clipped_not_refused(task_id: str) -> None:
    """Values whose sum overflows are finite: clipped like any other."""
    env = _make(task_id)
    try:
        env.reset(seed=0)
        action = np.zeros(ACTION_DIM)
        action[0], action[1], action[8] = 1e308, 1e308, -1e308
        env.step(action)
    finally:
        env.close()


@pytest.mark.parametrize("shape", [(ACTION_DIM - 1,), (1, ACTION_DIM), (2 * ACTION_DIM,)])
def test_wrong_action_shape(task_id: str, shape: tuple[int, ...]) -> None:
    env = _make(task_id)
    try:
        env.reset(seed=0)
        expected = re.escape(f"({ACTION_DIM},)") + ".*" + re.escape(str(shape))
        with pytest.raises(ValueError, match=expected):
            env.unwrapped.step(np.zeros(shape, np.float32))
    finally:
        env.close()


def test_out_of_range_actions_are_clipped(task_id: str) -> None:
    """An action of 5 moves the mocap targets exactly as 1 does (and 0.5 less)."""
    moved, step = {}, 0.0
    for scale in (5.0, 1.0, 0.5):
        env = _make(task_id)
        env.reset(seed=0)
        u = env.unwrapped
        step = MAX_SPEED / u.control_hz
        before = {side: u.mocap_pos(side) for side in ("left", "right")}
        action = np.zeros(ACTION_DIM, np.float32)
        action[0] = scale       # left dx
        action[8 + 1] = -scale  # right dy
        obs, *_ = env.step(action)
        moved[scale] = (u.mocap_pos("left") - before["left"],
                        u.mocap_pos("right") - before["right"], obs)
        env.close()
    np.testing.assert_allclose(moved[1.0][0], [step, 0, 0], atol=1e-12)
    np.testing.assert_allclose(moved[1.0][1], [0, -step, 0], atol=1e-12)
    np.testing.assert_array_equal(moved[5.0][0], moved[1.0][0])
    np.testing.assert_array_equal(moved[5.0][1], moved[1.0][1])
    _assert_obs_equal(moved[5.0][2], moved[1.0][2])
    np.testing.assert_allclose(moved[0.5][0], [step / 2, 0, 0], atol=1e-12)


def test_unknown_obs_mode(task_id: str) -> None:
    with pytest.raises(ValueError, match="'pixels'.*" + _valid_pattern(OBS_MODES)):
        _make(task_id, obs_mode="pixels")


def test_unknown_mode(task_id: str) -> None:
    valid = _valid_pattern(task_spec(task_id).modes)
    with pytest.raises(ValueError, match="'telepathy'.*" + valid):
        _make(task_id, mode="telepathy")


def test_unknown_perturbation_hook(task_id: str) -> None:
    valid = _valid_pattern(task_spec(task_id).hooks)
    with pytest.raises(ValueError, match="'no_such_hook'.*" + valid):
        _make(task_id, perturbations=["no_such_hook"])
    env = _make(task_id)
    try:
        with pytest.raises(ValueError, match="'no_such_hook'.*" + valid):
            env.reset(seed=0, options={"perturbations": [{"hook": "no_such_hook", "at_step": 3}]})
    finally:
        env.close()


# ---------------------------------------------------------------- reliability
def _mujoco_warnings(data: mujoco.MjData) -> dict[str, int]:
    """Every MuJoCo warning type that has fired since the last reset, with its count."""
    n = int(mujoco.mjtWarning.mjNWARNING)
    assert len(data.warning) == n
    return {mujoco.mjtWarning(i).name: int(data.warning[i].number)
            for i in range(n) if data.warning[i].number}


def test_random_action_soak(task_id: str) -> None:
    """10,000 random steps (seeded, with resets) stay finite, inside the
    observation space, physically sane and free of MuJoCo warnings."""
    env = _make(task_id, obs_mode="privileged")
    u = env.unwrapped
    rng = np.random.default_rng(1234)
    episodes = 0
    obs, _ = env.reset(seed=0)
    since_reset = 0
    try:
        for t in range(SOAK_STEPS):
            obs, reward, terminated, truncated, info = env.step(
                rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            )
            since_reset += 1
            for key, value in obs.items():
                if isinstance(value, np.ndarray):
                    assert np.all(np.isfinite(value)), (t, key)
            assert np.isfinite(reward) and 0.0 <= info["score"] <= 1.0
            assert np.all(np.isfinite(u.data.qpos)) and np.all(np.isfinite(u.data.qvel)), t
            assert env.observation_space.contains(obs), (t, obs["proprio"])
            for side in ("left", "right"):  # the fingers touch at 0: never pass through
                assert u.opening(side) > -FINGERS_CROSSED, (t, side, u.opening(side))
            if terminated or truncated or since_reset == SOAK_EPISODE_STEPS or (
                    t == SOAK_STEPS - 1):
                assert _mujoco_warnings(u.data) == {}, (t, episodes)
                episodes += 1
                since_reset = 0
                obs, _ = env.reset(seed=episodes)
    finally:
        env.close()
    assert episodes >= 2


@pytest.mark.parametrize("control_hz", [None, 5])
def test_time_limit_truncates_through_plain_gymnasium(task_id: str,
                                                      control_hz: int | None) -> None:
    """The env truncates itself at the task's simulated seconds, so plain
    ``gym.make`` (what SB3, RecordVideo scripts and Minari use) ends an
    episode where ``ltbench.make`` does, at every control rate."""
    spec = task_spec(task_id)
    assert gym.spec(spec.id).max_episode_steps is None  # no TimeLimit counting one rate's steps
    kwargs = {} if control_hz is None else {"control_hz": control_hz}
    hz = spec.default_control_hz if control_hz is None else control_hz
    limit = round(spec.episode_seconds * hz)
    env = gym.make(spec.id, **kwargs)
    ours = _make(task_id, **kwargs)
    try:
        assert env.unwrapped.max_episode_steps == ours.unwrapped.max_episode_steps == limit
        env.reset(seed=0)
        for t in range(1, limit + 1):
            _, _, terminated, truncated, _ = env.step(np.zeros(ACTION_DIM, np.float32))
            assert not terminated, t
            assert truncated == (t == limit), t
        # the same simulated time at every control rate
        assert env.unwrapped.data.time == pytest.approx(spec.episode_seconds, abs=1.0 / hz)
    finally:
        env.close()
        ours.close()


def test_make_vec_truncates_at_the_time_limit_at_5_hz() -> None:
    spec = task_spec("Relay-v0")
    limit = round(spec.episode_seconds * 5)
    envs = gym.make_vec(spec.id, num_envs=2, vectorization_mode="sync", control_hz=5)
    try:
        envs.reset(seed=0)
        zeros = np.zeros((2, ACTION_DIM), np.float32)
        for t in range(1, limit + 1):
            _, _, terminated, truncated, _ = envs.step(zeros)
            assert not terminated.any(), t
            assert truncated.tolist() == [t == limit] * 2, t
    finally:
        envs.close()


def test_a_prefix_counts_towards_the_time_limit() -> None:
    """The time limit counts from the episode's first step: after an expert
    prefix of k steps, the episode truncates k steps earlier."""
    env = _make("Relay-v0", control_hz=5)
    try:
        env.reset(seed=0, options={"prefix": "expert", "until_stage": "tap_b"})
        u = env.unwrapped
        played = u.step_count
        assert played > 0
        for t in range(played + 1, u.max_episode_steps + 1):
            _, _, terminated, truncated, _ = env.step(np.zeros(ACTION_DIM, np.float32))
            assert not terminated and truncated == (t == u.max_episode_steps), t
    finally:
        env.close()

"""Determinism (DESIGN 3.5, 10): a seed fixes the episode, bit for bit, in one
process and across processes; different seeds give different episodes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import ltbench
from ltbench.core.policy import batch_obs, make_policy
from ltbench.core.types import ACTION_DIM
from ltbench.evaluation.rollout import StreamHash, run_episodes

SHORT = {"privileged": 400, "state+rgb": 25}
"""Steps of the hashed random-action rollouts, per obs_mode (images are slow)."""


def rollout_hash(task: str, seed: int, obs_mode: str, steps: int) -> str:
    """SHA-256 of a seeded random-action rollout: observations, actions,
    rewards, scores and ends, through resets. Imported by the fresh process."""
    env = ltbench.make(task, obs_mode=obs_mode)
    rng = np.random.default_rng(seed + 1000)
    h = StreamHash()
    obs, _ = env.reset(seed=seed)
    h.obs(obs)
    try:
        for _ in range(steps):
            action = rng.uniform(-1, 1, ACTION_DIM).astype(np.float32)
            h.action(action)
            obs, reward, terminated, truncated, info = env.step(action)
            h.obs(obs)
            h.obs({"reward": np.float64(reward), "score": np.float64(info["score"]),
                   "ends": np.array([terminated, truncated])})
            if terminated or truncated:
                obs, _ = env.reset()
                h.obs(obs)
    finally:
        env.close()
    return h.hexdigest()


EPISODE_HZ = {"control_hz": 5}
"""The runner's whole episodes run at 5 Hz: the same simulator and code paths
as at 30 Hz (``substeps`` physics steps a control step), six times fewer steps."""


def episode_hashes(task: str) -> dict[str, str]:
    """Whole-episode hashes from the runner, for the expert and the random policy."""
    return {
        policy: next(run_episodes(task, policy, seed=11, env_kwargs=EPISODE_HZ)).sha256
        for policy in ("expert", "random")
    }


def all_hashes(task: str) -> dict[str, str]:
    out = {f"rollout/{mode}": rollout_hash(task, 3, mode, steps) for mode, steps in SHORT.items()}
    return {**out, **episode_hashes(task)}


# ------------------------------------------------------------------ in process
@pytest.mark.parametrize("obs_mode", sorted(SHORT))
def test_same_seed_same_hash(task_id: str, obs_mode: str) -> None:
    a = rollout_hash(task_id, 3, obs_mode, SHORT[obs_mode])
    assert rollout_hash(task_id, 3, obs_mode, SHORT[obs_mode]) == a
    assert rollout_hash(task_id, 4, obs_mode, SHORT[obs_mode]) != a


def test_fresh_process_gives_the_same_hashes(task_id: str) -> None:
    """Rollouts and the runner's whole episodes (expert and random) hash the same
    in a fresh process, with another string-hash salt; seeds tell episodes apart."""
    code = (
        "import json, sys; sys.path.insert(0, sys.argv[1]);"
        "from test_determinism import all_hashes;"
        "print(json.dumps(all_hashes(sys.argv[2])))"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}  # a different string-hash salt
    out = subprocess.run(
        [sys.executable, "-c", code, str(Path(__file__).parent), task_id],
        capture_output=True, text=True, check=True, env=env, timeout=300,
    )
    theirs = json.loads(out.stdout.strip().splitlines()[-1])
    mine = all_hashes(task_id)
    assert theirs == mine  # the runner's whole episodes too, in another process
    assert mine["expert"] != mine["random"]
    other = next(run_episodes(task_id, "expert", seed=12, env_kwargs=EPISODE_HZ)).sha256
    assert other != mine["expert"]


# ------------------------------------------------------------------ the seed
def test_reset_with_the_same_seed_repeats_the_start(task_id: str) -> None:
    env, other = ltbench.make(task_id, obs_mode="privileged"), ltbench.make(
        task_id, obs_mode="privileged")
    first, _ = env.reset(seed=21)
    env.step(env.action_space.sample())
    again, _ = env.reset(seed=21)
    elsewhere, _ = other.reset(seed=21)
    for obs in (again, elsewhere):
        for key in first:
            np.testing.assert_array_equal(np.asarray(obs[key]), np.asarray(first[key]), key)


def test_different_seeds_give_different_layouts(task_id: str) -> None:
    env = ltbench.make(task_id)
    u = env.unwrapped
    layouts = []
    for seed in range(6):
        obs, _ = env.reset(seed=seed)
        layouts.append(u._object_poses()[:, :3].copy())  # true positions, seen or not
        assert obs["objects"].shape[0] == len(u.object_names)
    for i in range(len(layouts)):
        for j in range(i):
            assert np.abs(layouts[i] - layouts[j]).max() > 0.005, (i, j)
    env.close()


# ------------------------------------------------------------------ policies
def test_random_policy_is_seeded(task_id: str) -> None:
    env = ltbench.make(task_id)
    obs, _ = env.reset(seed=0)
    batch = batch_obs(obs)

    def actions(seed: int, n: int = 20) -> np.ndarray:
        policy = make_policy("random", env, seed=seed)
        return np.stack([policy.act(batch) for _ in range(n)])

    a = actions(7)
    np.testing.assert_array_equal(actions(7), a)
    assert not np.array_equal(actions(8), a)
    assert len(np.unique(a.reshape(-1, ACTION_DIM), axis=0)) == len(a)  # not constant
    # reseeding by reset(seeds=...) restarts the stream
    policy = make_policy("random", env, seed=99)
    policy.reset(seeds=[5])
    first = np.stack([policy.act(batch) for _ in range(5)])
    policy.reset(seeds=[5])
    np.testing.assert_array_equal(np.stack([policy.act(batch) for _ in range(5)]), first)

"""Batched evaluation plays the sequential runner's episodes."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from ltbench.core.errors import ConfigError
from ltbench.core.types import EpisodeResult
from ltbench.evaluation.rollout import run_episodes
from ltbench.evaluation.vector import ThreadedVectorEnv, make_vector_env, run_episodes_vector

SEED = 1_000_000
HZ = {"control_hz": 5}


def record(r: EpisodeResult, with_hash: bool = True) -> tuple[Any, ...]:
    """Everything an episode reports but its timings."""
    row = (r.task, r.config, r.split, r.mode, r.policy, r.seed, r.score, r.success,
           tuple(r.stages), r.steps, repr(r.fired), tuple(r.recovered), r.extra)
    return (*row, r.sha256) if with_hash else row


@pytest.fixture(scope="module")
def single_step_sequential() -> list[EpisodeResult]:
    return list(run_episodes("Relay-v0", "single_step", seed=SEED, episodes=3, env_kwargs=HZ))


def test_noisy_perturbed_expert_matches_the_sequential_runner_bit_for_bit() -> None:
    """Two envs for three episodes: one env takes a second episode (a seeded
    reset, a policy stream reseeded) while the other runs as filler."""
    kwargs: dict[str, Any] = {"seed": SEED, "episodes": 3, "perturb": "push_gripper",
                              "env_kwargs": HZ, "policy_kwargs": {"noise": 0.03},
                              "configs": [0, 0, 0]}
    seq = list(run_episodes("Relay-v0", "expert", **kwargs))
    vec = list(run_episodes_vector("Relay-v0", "expert", num_envs=2, **kwargs))
    assert [r.seed for r in vec] == [SEED, SEED + 1, SEED + 2]  # in episode order
    assert [record(r) for r in vec] == [record(r) for r in seq]
    assert all(r.fired and r.success for r in vec)  # the perturbation ran and was recorded
    assert len({r.steps for r in vec}) > 1  # episodes of different lengths
    assert all(r.latency_ms_mean > 0 and r.wall_s > 0 for r in vec)


def test_learned_policy_on_one_env_matches_bit_for_bit(
        single_step_sequential: list[EpisodeResult]) -> None:
    vec = list(run_episodes_vector("Relay-v0", "single_step", seed=SEED, episodes=3,
                                   num_envs=1, env_kwargs=HZ))
    assert [record(r) for r in vec] == [record(r) for r in single_step_sequential]


def test_learned_policy_in_a_batch_plays_the_same_episodes(
        single_step_sequential: list[EpisodeResult]) -> None:
    vec = list(run_episodes_vector("Relay-v0", "single_step", seed=SEED, episodes=3,
                                   num_envs=8, env_kwargs=HZ))  # capped at 3 envs
    assert [record(r, with_hash=False) for r in vec] == [
        record(r, with_hash=False) for r in single_step_sequential]


def test_threaded_vector_env_plays_the_same_episodes_bit_for_bit() -> None:
    """Environments stepped in two threads: the same episodes, hashes and
    order as in the plain vector env (a learned policy, batched, and the
    expert with a perturbation and a second episode on one environment)."""
    for policy, kwargs in (("single_step", {}),
                           ("expert", {"perturb": "push_gripper", "configs": [0, 0, 0]})):
        plain, threaded = (
            list(run_episodes_vector("Relay-v0", policy, seed=SEED, episodes=3, num_envs=2,
                                     env_threads=threads, env_kwargs=HZ, **kwargs))
            for threads in (1, 2))
        assert [record(r) for r in threaded] == [record(r) for r in plain], policy
    envs = make_vector_env("Relay-v0", 3, env_threads=2)
    try:
        assert isinstance(envs, ThreadedVectorEnv) and envs.threads == 2
    finally:
        envs.close()


@pytest.mark.parametrize("threads", [1, 2])
def test_an_idle_environment_is_not_stepped(threads: int) -> None:
    envs = make_vector_env("Relay-v0", 3, env_threads=threads, **HZ)
    try:
        first, _ = envs.reset(seed=[1, 2, 3])
        envs.idle[1] = True
        obs, reward, terminated, truncated, _ = envs.step(np.ones((3, 16), np.float32))
        steps = [e.unwrapped.step_count for e in envs.envs]
        assert steps == [1, 0, 1]  # the idle one took no step, the others did
        for key in obs:  # it shows the observation its reset left
            np.testing.assert_array_equal(obs[key][1], first[key][1])
        assert reward[1] == 0.0 and not terminated[1] and not truncated[1]
        assert not np.array_equal(obs["proprio"][0], first["proprio"][0])
    finally:
        envs.close()


def test_threaded_env_refuses_images() -> None:
    with pytest.raises(ConfigError, match="env_threads > 1 needs an observation without images"):
        make_vector_env("Relay-v0", 2, obs_mode="rgb", env_threads=2)
    with pytest.raises(ConfigError, match="env_threads must be >= 1, got 0"):
        make_vector_env("Relay-v0", 2, env_threads=0)


def test_bad_arguments_raise() -> None:
    with pytest.raises(ConfigError, match="configs has 1 entries for 2 episodes"):
        next(run_episodes_vector("Relay-v0", "random", seed=SEED, episodes=2, configs=[0]))
    with pytest.raises(ConfigError, match="num_envs must be >= 1, got 0"):
        next(run_episodes_vector("Relay-v0", "random", seed=SEED, episodes=2, num_envs=0))

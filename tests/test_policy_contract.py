"""The policy interface (DESIGN 5), checked on every registered policy.

Each policy drives a ``SyncVectorEnv`` of three Relay environments. Besides
the registered policies, a small stateful test policy (a per-environment
step counter) pins down ``reset(mask, seeds)`` exactly, since the random
policy and the expert hold little state.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from sb3_model import sb3_checkpoint

import ltbench
from ltbench.core.policy import Policy, PredictPolicy, batch_obs, make_policy
from ltbench.core.registry import policy_entry_points
from ltbench.core.types import ACTION_DIM, ActionBatch, BoolMask, ObsBatch, PolicyMetadata
from ltbench.learning.learned import LearnedPolicy

TASK = "ltbench/Relay-v0"
N_ENVS = 3
DRIVE_STEPS = 1300
"""About two expert episodes (and one random-policy time limit) per environment."""


class CounterPolicy(Policy):
    """Outputs, per environment, the steps since its last reset plus the seed
    it was reset with, encoded in [-1, 1): its whole state is visible."""

    metadata = PolicyMetadata(name="counter")

    def __init__(self, env: Any = None, *, seed: int | None = None, **_: Any) -> None:
        super().__init__(int(getattr(env, "num_envs", 1)))
        self.count = np.zeros(self.num_envs, np.int64)
        self.offset = np.zeros(self.num_envs, np.int64)

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        self.count[mask] = 0
        for i in map(int, np.flatnonzero(mask)):
            seed = None if seeds is None else seeds[i]
            if seed is not None:
                self.offset[i] = seed

    def act(self, obs: ObsBatch) -> ActionBatch:
        assert obs["proprio"].shape[0] == self.num_envs
        value = ((self.count + self.offset) % 1000) / 500.0 - 1.0
        self.count += 1
        return np.repeat(value[:, None], ACTION_DIM, axis=1).astype(np.float32)


# name -> (registered name or None for the counter, extra keyword arguments)
POLICIES: dict[str, tuple[str | None, dict[str, Any]]] = {
    **{name: (name, {}) for name in sorted(policy_entry_points())},
    "expert+noise": ("expert", {"noise": 0.2}),
    "counter": (None, {}),
}


def _build(case: str, env: Any, seed: int) -> Policy:
    name, kwargs = POLICIES[case]
    if name is None:
        return CounterPolicy(env, seed=seed)
    if name == "sb3":
        kwargs = {**kwargs, "checkpoint": sb3_checkpoint()}
    return make_policy(name, env, seed=seed, **kwargs)


OBS_MODE = {"oracle_stage": "privileged"}
"""Policies that read more than the state observation."""


def _vector_env(case: str = "") -> gym.vector.SyncVectorEnv:
    mode = OBS_MODE.get(case, "state")
    return gym.vector.SyncVectorEnv(
        [lambda: ltbench.make(TASK, obs_mode=mode) for _ in range(N_ENVS)]
    )


def _assert_deep_equal(a: Any, b: Any, path: str = "obs") -> None:
    assert type(a) is type(b), path
    if isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for key in a:
            _assert_deep_equal(a[key], b[key], f"{path}[{key!r}]")
    elif isinstance(a, tuple | list):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_deep_equal(x, y, f"{path}[{i}]")
    elif isinstance(a, np.ndarray):
        assert a.dtype == b.dtype and a.shape == b.shape, path
        np.testing.assert_array_equal(a, b, err_msg=path)
    else:
        assert a == b, path


def _env_obs(obs: ObsBatch, i: int) -> dict[str, Any]:
    """Environment ``i``'s observation out of a batch."""
    return {k: v[i] if isinstance(v, tuple) else np.array(v[i]) for k, v in obs.items()}


@pytest.fixture(params=sorted(POLICIES))
def case(request: pytest.FixtureRequest) -> str:
    return str(request.param)


# ------------------------------------------------------------------- act
def test_registry_lists_the_builtin_policies() -> None:
    assert {"random", "expert"} <= set(policy_entry_points())


def test_act_shape_dtype_and_range(case: str) -> None:
    envs = _vector_env(case)
    try:
        obs, _ = envs.reset(seed=[0, 1, 2])
        policy = _build(case, envs, seed=0)
        policy.reset()
        assert policy.num_envs == N_ENVS and policy.context_length >= 1
        assert isinstance(policy.metadata, PolicyMetadata) and policy.metadata.name
        for _ in range(5):
            actions = policy.act(obs)
            assert isinstance(actions, np.ndarray)
            assert actions.shape == (N_ENVS, ACTION_DIM) and actions.dtype == np.float32
            assert np.all(np.isfinite(actions))
            assert actions.min() >= -1.0 and actions.max() <= 1.0
            obs, *_ = envs.step(actions)
    finally:
        envs.close()


def test_act_does_not_mutate_its_input(case: str) -> None:
    envs = _vector_env(case)
    try:
        obs, _ = envs.reset(seed=[3, 4, 5])
        policy = _build(case, envs, seed=0)
        policy.reset()
        for _ in range(3):
            before = copy.deepcopy(obs)
            actions = policy.act(obs)
            _assert_deep_equal(obs, before)
            obs, *_ = envs.step(actions)
    finally:
        envs.close()


# ------------------------------------------------------------------ reset
def test_reset_clears_exactly_the_masked_environments(case: str) -> None:
    envs = _vector_env(case)
    try:
        obs, _ = envs.reset(seed=[0, 1, 2])
        policy, twin = _build(case, envs, seed=5), _build(case, envs, seed=5)
        for p in (policy, twin):
            p.reset()
            for _ in range(4):  # the same history for both
                p.act(obs)
        mask = np.array([True, False, True])
        policy.reset(mask, seeds=[100, None, 102])
        fresh = _build(case, envs, seed=77)
        fresh.reset(seeds=[100, 101, 102])
        for _ in range(3):
            a, t, f = policy.act(obs), twin.act(obs), fresh.act(obs)
            np.testing.assert_array_equal(a[mask], f[mask])  # as if new, with those seeds
            np.testing.assert_array_equal(a[~mask], t[~mask])  # untouched
    finally:
        envs.close()


def test_counter_policy_reset_semantics() -> None:
    """The stateful test policy, step by step: what reset(mask) must mean."""
    envs = _vector_env()
    try:
        obs, _ = envs.reset(seed=0)
        policy = CounterPolicy(envs)

        def counts() -> list[int]:
            return np.rint((policy.act(obs)[:, 0] + 1.0) * 500.0).astype(int).tolist()

        assert counts() == [0, 0, 0]
        assert counts() == [1, 1, 1]
        policy.reset(np.array([False, True, False]))
        assert counts() == [2, 0, 2]
        policy.reset(np.array([True, False, False]), seeds=[40, 50, 60])
        assert counts() == [40, 1, 3]  # only the masked seed is taken
        policy.reset()  # no seeds: the counts restart, the offsets stay
        assert counts() == [40, 0, 0]
    finally:
        envs.close()


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_reset_rejects_a_bad_mask_or_seeds(name: str) -> None:
    envs = _vector_env(name)
    try:
        policy = _build(name, envs, seed=0)
        with pytest.raises(ValueError, match=r"mask must have shape \(3,\), got \(2,\)"):
            policy.reset(np.array([True, False]))
        with pytest.raises(ValueError, match="seeds must have 3 entries, got 2"):
            policy.reset(seeds=[1, 2])
    finally:
        envs.close()


# -------------------------------------------------------------- vector env
def _drive_vector(case: str, seeds: list[int], policy_seeds: list[int]) -> list[list[Any]]:
    """One policy instance drives the vector env with autoreset (gymnasium's
    default, next-step mode); per environment, one record per step."""
    envs = _vector_env(case)
    records: list[list[Any]] = [[] for _ in range(N_ENVS)]
    try:
        obs, _ = envs.reset(seed=seeds)
        policy = _build(case, envs, seed=3)
        policy.reset(seeds=policy_seeds)
        exact_expert = POLICIES[case] == ("expert", {})
        ended = np.zeros(N_ENVS, bool)
        for _ in range(DRIVE_STEPS):
            expected = [e.unwrapped.expert_action() for e in envs.envs]
            actions = policy.act(obs)
            if exact_expert:  # each row is its own environment's expert action
                for i in range(N_ENVS):
                    np.testing.assert_array_equal(actions[i], np.clip(expected[i], -1, 1))
            obs, reward, terminated, truncated, _ = envs.step(actions)
            if ended.any():  # these environments just returned a new episode's start
                policy.reset(ended)
            for i in range(N_ENVS):
                records[i].append((actions[i].copy(), _env_obs(obs, i), float(reward[i]),
                                   bool(terminated[i]), bool(truncated[i])))
            ended = terminated | truncated
    finally:
        envs.close()
    return records


def _drive_alone(case: str, seed: int, policy_seed: int) -> list[Any]:
    """The same, for one environment on its own (reset by hand where the
    vector env autoresets: on the step after an episode ends)."""
    env = ltbench.make(TASK, obs_mode=OBS_MODE.get(case, "state"))
    out: list[Any] = []
    try:
        obs, _ = env.reset(seed=seed)
        policy = _build(case, env, seed=3)
        policy.reset(seeds=[policy_seed])
        ended = False
        for _ in range(DRIVE_STEPS):
            action = policy.act(batch_obs(obs))[0]
            if ended:
                obs, _ = env.reset()
                reward, terminated, truncated = 0.0, False, False
                policy.reset()
            else:
                obs, reward, terminated, truncated, _ = env.step(action)
            out.append((action.copy(), obs, float(reward), terminated, truncated))
            ended = terminated or truncated
    finally:
        env.close()
    return out


def _is_batched(case: str) -> bool:
    """A network policy's rows are compared among themselves: its arithmetic
    may differ in the last bit between a batch of 3 and a batch of 1."""
    envs = _vector_env(case)
    try:
        return isinstance(_build(case, envs, seed=0), LearnedPolicy | PredictPolicy)
    finally:
        envs.close()


BATCHED = sorted(c for c in POLICIES if _is_batched(c))
"""Policies that run one network forward for all environments."""
SINGLE = sorted(set(POLICIES) - set(BATCHED))


@pytest.mark.parametrize("case", SINGLE)
def test_one_instance_drives_a_vector_env_without_mixing(case: str) -> None:
    seeds, policy_seeds = [0, 1, 2], [10, 11, 12]
    vector = _drive_vector(case, seeds, policy_seeds)
    for i in range(N_ENVS):
        alone = _drive_alone(case, seeds[i], policy_seeds[i])
        assert len(alone) == len(vector[i])
        episodes_ended = 0
        for t, (v, a) in enumerate(zip(vector[i], alone, strict=True)):
            np.testing.assert_array_equal(v[0], a[0], err_msg=f"env {i} action at step {t}")
            for key in a[1]:
                np.testing.assert_array_equal(np.asarray(v[1][key]), np.asarray(a[1][key]),
                                              err_msg=f"env {i} obs[{key!r}] at step {t}")
            assert v[2:] == a[2:], (i, t)
            episodes_ended += v[3] or v[4]
        assert episodes_ended >= 1, "the drive should cross an autoreset"


@pytest.mark.parametrize("case", BATCHED)
def test_a_batched_policy_keeps_environments_apart(case: str) -> None:
    """Changing one environment's observations, over many steps, leaves the
    other environments' actions bit for bit the same (same batch size, so the
    arithmetic is the same): no state, noise or computation crosses rows."""
    envs = _vector_env(case)
    try:
        obs, _ = envs.reset(seed=[0, 1, 2])
        policy, twin = _build(case, envs, seed=9), _build(case, envs, seed=9)
        policy.reset(seeds=[1, 2, 3])
        twin.reset(seeds=[1, 2, 3])
        rng = np.random.default_rng(0)
        for step in range(40):
            other = copy.deepcopy(obs)
            other["proprio"][1] += rng.normal(0, 0.05, other["proprio"][1].shape)
            a, b = policy.act(obs), twin.act(other)
            np.testing.assert_array_equal(a[[0, 2]], b[[0, 2]], err_msg=f"step {step}")
            assert not np.array_equal(a[1], b[1])
            obs, _, term, trunc, _ = envs.step(a)
            policy.reset(term | trunc)
            twin.reset(term | trunc)
    finally:
        envs.close()


def test_the_hidden_reading_oracle_acts_on_the_hidden_state_and_only_it_does() -> None:
    """``oracle_stage`` with ``hidden_dim = -1`` (Circuit's upper bound) reads
    the privileged target; without it, the hidden state changes nothing."""
    from ltbench.baselines.oracle_stage import make
    from ltbench.core.errors import ConfigError

    env = ltbench.make("Circuit-v0", mode="one_shot", obs_mode="privileged", control_hz=5)
    obs, _ = env.reset(seed=3)
    other = {**obs, "hidden": 1.0 - np.asarray(obs["hidden"])}
    tiny = {"d_model": 32, "n_blocks": 1, "chunk": 2}
    for hidden_dim, differs in ((-1, True), (0, False)):
        actions = []
        for o in (obs, other):
            policy = make(env, seed=0, model={**tiny, "hidden_dim": hidden_dim})
            actions.append(policy.act(batch_obs(o)))
        assert policy.spec.model.hidden_dim == (13 if hidden_dim else 0)
        assert (not np.array_equal(*actions)) == differs, hidden_dim
    env.close()
    from ltbench.learning.learned import build_policy

    state = ltbench.make("Circuit-v0", mode="one_shot", control_hz=5)
    with pytest.raises(ConfigError, match="reads the privileged hidden state"):
        build_policy("single_step", state, seed=0, checkpoint=None, num_envs=None,
                     config={**tiny, "hidden_dim": -1})
    state.close()

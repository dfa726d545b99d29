"""The policy interface every ltbench policy implements (DESIGN 5).

Batch-first, so that a vectorised environment and a batched model forward go
together:

- ``reset(mask, seeds)`` clears the memory of the environments in ``mask``
  (and reseeds their random streams when ``seeds`` is given);
- ``act(obs_batch)`` returns one action per environment for this step;
- ``context_length`` is the context the policy was built for: the frames a
  fixed-context baseline sees (``FIXED_CONTEXT``), and for a sequence policy
  the training sequence length. A sequence policy's state at inference runs
  from the episode's start (the KV transformer's cache holds the whole
  episode), so it may still carry evidence from further back than that;
- ``metadata`` names the policy, its parameter count and its training data.

A policy that keeps state keeps all of it in arrays whose size does not
depend on elapsed time, or says so (``metadata.constant_memory``). The
scripted expert is the one policy bound to the environment it drives: it is
built with that (vector) environment and reads its simulator state; no other
policy may.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError
from ltbench.core.types import ACTION_DIM, ActionBatch, BoolMask, ObsBatch, PolicyMetadata

FIXED_CONTEXT = {"random": 1, "expert": 1, "single_step": 1, "oracle_stage": 1, "history": 5}
"""Policies with one context length, and the one their rows record (history:
the current frame and one four steps back, ``ltbench.baselines.history.DEFAULT_GAP``
= 4). Every other policy is a sequence policy, swept over context lengths."""


class Policy(abc.ABC):
    """Base class of every policy. Subclasses implement ``_reset`` and ``act``."""

    metadata: PolicyMetadata
    context_length: int = 1

    def __init__(self, num_envs: int) -> None:
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        self.num_envs = num_envs

    def reset(
        self, mask: BoolMask | None = None, seeds: Sequence[int | None] | None = None
    ) -> None:
        """Clear the memory of the environments in ``mask`` (all when ``None``).

        ``seeds``, one per environment, reseeds the random streams of the
        masked environments (``None`` entries keep theirs).
        """
        m = np.ones(self.num_envs, bool) if mask is None else np.asarray(mask, bool)
        if m.shape != (self.num_envs,):
            raise ConfigError(f"mask must have shape ({self.num_envs},), got {m.shape}")
        if seeds is not None and len(seeds) != self.num_envs:
            raise ConfigError(f"seeds must have {self.num_envs} entries, got {len(seeds)}")
        self._reset(m, seeds)

    @abc.abstractmethod
    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None: ...

    @abc.abstractmethod
    def act(self, obs: ObsBatch) -> ActionBatch:
        """One action per environment, shape ``(num_envs, 16)``, float32 in [-1, 1]."""


class _PerEnvRandom(Policy):
    """A policy whose only state is one random stream per environment."""

    def __init__(self, num_envs: int, seed: int | None) -> None:
        super().__init__(num_envs)
        root = np.random.SeedSequence(seed)
        self.rngs = [np.random.default_rng(s) for s in root.spawn(num_envs)]

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        for i in map(int, np.flatnonzero(mask)):
            seed = None if seeds is None else seeds[i]
            if seed is not None:
                self.rngs[i] = np.random.default_rng(seed)


class RandomPolicy(_PerEnvRandom):
    """Uniform random actions in [-1, 1]; seeded per environment."""

    metadata = PolicyMetadata(name="random")

    def __init__(self, env: Any = None, *, num_envs: int | None = None, seed: int | None = None,
                 **_: Any) -> None:
        super().__init__(num_envs or _num_envs(env), seed)

    def act(self, obs: ObsBatch) -> ActionBatch:
        return np.stack(
            [rng.uniform(-1, 1, ACTION_DIM).astype(np.float32) for rng in self.rngs]
        )


class ExpertPolicy(_PerEnvRandom):
    """The task's scripted expert, bound to the (vector) environment it drives.

    Each action comes from the environment's ``expert_action()`` (privileged
    simulator state), plus Gaussian noise of scale ``noise`` from the
    policy's per-environment streams, clipped to [-1, 1]. ``clean`` holds
    the last step's noise-free actions: the labels of noisy demonstrations.
    """

    metadata = PolicyMetadata(name="expert")

    def __init__(self, env: Any, *, seed: int | None = None, noise: float = 0.0,
                 **_: Any) -> None:
        if env is None:
            raise ConfigError("the expert policy needs the environment it drives")
        if noise < 0:
            raise ConfigError(f"noise must be >= 0, got {noise}")
        super().__init__(_num_envs(env), seed)
        self.env, self.noise = env, float(noise)
        self.clean = np.zeros((self.num_envs, ACTION_DIM), np.float32)

    def act(self, obs: ObsBatch) -> ActionBatch:
        if hasattr(self.env, "call") and hasattr(self.env, "num_envs"):
            actions = np.stack(self.env.call("expert_action")).astype(np.float32)
        else:
            actions = self.env.unwrapped.expert_action()[None].astype(np.float32)
        self.clean = np.clip(actions, -1, 1)
        if self.noise:
            for i, rng in enumerate(self.rngs):
                actions[i] += rng.normal(0, self.noise, ACTION_DIM).astype(np.float32)
        return np.clip(actions, -1, 1)


class PredictPolicy(Policy):
    """Anything with stable-baselines3's ``predict`` as an ltbench policy.

    ``model.predict(observation, state, episode_start, deterministic)``
    returns ``(actions, state)``, as every stable-baselines3 algorithm (and
    sb3-contrib's recurrent ones) does. The observation batch passes through
    with only ``keys`` (default: those of ``model.observation_space`` when it
    is a Dict space, else every array key; the instruction is text, which
    stable-baselines3 cannot take). A recurrent model's ``state`` is kept
    between steps and ``episode_start`` tells it where episodes begin, so
    ``reset`` clears it as it does any policy's memory.
    """

    def __init__(self, model: Any, num_envs: int, *, name: str = "predict",
                 keys: Sequence[str] | None = None, deterministic: bool = True,
                 context_length: int = 1, flatten: Any = None) -> None:
        super().__init__(num_envs)
        if not callable(getattr(model, "predict", None)):
            raise ConfigError(f"{type(model).__name__} has no predict method to wrap")
        space = getattr(model, "observation_space", None)
        if keys is None and space is not None and hasattr(space, "spaces") and flatten is None:
            keys = list(space.spaces)
        self.model, self.keys, self.deterministic = model, keys, deterministic
        self.flatten = flatten
        """A :class:`ltbench.core.wrappers.StateFlattener` for a model trained on
        ``FlattenForSB3`` (each observation is flattened as the wrapper does)."""
        self.context_length = context_length
        count = sum(p.numel() for p in model.policy.parameters()) \
            if hasattr(getattr(model, "policy", None), "parameters") else 0
        self.metadata = PolicyMetadata(name=name, parameter_count=int(count),
                                       trained_on="wrapped by PredictPolicy")
        self._state: Any = None
        self._start = np.ones(num_envs, dtype=bool)

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        self._start |= mask

    def _flattened(self, obs: ObsBatch) -> Any:
        rows = [self.flatten.flatten({k: v[i] for k, v in obs.items()})
                for i in range(self.num_envs)]
        if isinstance(rows[0], dict):
            return {k: np.stack([r[k] for r in rows]) for k in rows[0]}
        return np.stack(rows)

    def act(self, obs: ObsBatch) -> ActionBatch:
        if self.flatten is not None:
            return self._predict(self._flattened(obs))
        keys = self.keys if self.keys is not None else [
            k for k, v in obs.items() if not isinstance(v, tuple | list)]
        missing = [k for k in keys if k not in obs]
        if missing:
            raise ConfigError(f"the wrapped model reads {missing}, which the observation lacks "
                              f"(it has {sorted(obs)})")
        return self._predict({k: np.asarray(obs[k]) for k in keys})

    def _predict(self, batch: Any) -> ActionBatch:
        actions, self._state = self.model.predict(batch, state=self._state,
                                                  episode_start=self._start.copy(),
                                                  deterministic=self.deterministic)
        self._start[:] = False
        out = np.asarray(actions, np.float32).reshape(self.num_envs, -1)
        if out.shape[1] != ACTION_DIM:
            raise ConfigError(f"the wrapped model returned actions of shape "
                              f"{np.shape(actions)}; need ({self.num_envs}, {ACTION_DIM})")
        return np.clip(out, -1.0, 1.0)


def load_sb3(env: Any = None, *, checkpoint: str | None = None, algo: str = "PPO",
             seed: int | None = None, num_envs: int | None = None,
             **kwargs: Any) -> PredictPolicy:
    """The ``sb3`` policy: a saved stable-baselines3 model (``ALGO.save`` zip).

    A model trained on ``ltbench.core.wrappers.FlattenForSB3`` (a ``Box``, or a
    ``Dict`` of ``state`` and images) sees each observation flattened as the
    wrapper does; one trained on a ``Dict`` of the env's own arrays (through
    ``FilterObservation``) gets those keys."""
    import stable_baselines3

    if checkpoint is None:
        raise ConfigError("the sb3 policy needs a model: --checkpoint MODEL.zip (saved by "
                          "stable-baselines3's ALGO.save)")
    path = Path(checkpoint)
    if not path.is_file():
        raise ConfigError(f"sb3 model {path} does not exist (need the .zip ALGO.save wrote)")
    cls = getattr(stable_baselines3, algo, None)
    if cls is None:
        raise ConfigError(f"stable-baselines3 has no algorithm {algo!r}")
    try:
        model = cls.load(path, device="cpu")
    except Exception as err:  # a zip of something else, or another algorithm's
        raise ConfigError(f"cannot read {path} as a stable-baselines3 {algo} model "
                          f"({type(err).__name__}: {err})") from err
    if seed is not None:
        model.set_random_seed(seed)
    return PredictPolicy(model, num_envs or _num_envs(env), name=f"sb3-{algo}",
                         flatten=_flattener_for(model.observation_space, env, path), **kwargs)


def _flattener_for(space: Any, env: Any, path: Path) -> Any:
    """The :class:`ltbench.core.wrappers.StateFlattener` a model trained on
    ``FlattenForSB3`` needs (``None`` for a model on the env's own keys)."""
    from gymnasium import spaces

    from ltbench.core.wrappers import StateFlattener

    flat = isinstance(space, spaces.Box) or (
        isinstance(space, spaces.Dict) and "state" in space.spaces)
    if not flat or env is None:
        return None
    source = getattr(env, "single_observation_space", env.observation_space)
    flattener = StateFlattener(source)
    theirs = space if isinstance(space, spaces.Box) else space.spaces["state"]
    if theirs.shape != flattener.state_space.shape:
        raise ConfigError(f"{path} reads a state of shape {theirs.shape}, but FlattenForSB3 "
                          f"gives {flattener.state_space.shape} here: was it trained on "
                          f"another task or observation mode?")
    return flattener


def _num_envs(env: Any) -> int:
    if env is None:
        return 1
    return int(getattr(env, "num_envs", 1))


def make_policy(name: str, env: Any = None, **kwargs: Any) -> Policy:
    """Build a registered policy by name (``ltbench.policies`` entry points)."""
    from ltbench.core.registry import policy_factory

    policy = policy_factory(name)(env, **kwargs)
    if not isinstance(policy, Policy):
        raise ConfigError(f"policy {name!r} factory returned {type(policy).__name__}, not a Policy")
    return policy


def batch_obs(obs: dict[str, Any]) -> ObsBatch:
    """One environment's observation as a batch of one."""
    return {k: (v,) if isinstance(v, str) else np.asarray(v)[None] for k, v in obs.items()}


def policy_chunk(policy: Policy, obs: Mapping[str, Any]) -> np.ndarray:
    """``act_chunk(obs)`` (``(num_envs, H, 16)``), or ``act(obs)`` as a chunk of one."""
    act_chunk = getattr(policy, "act_chunk", None)
    out = act_chunk(obs) if act_chunk is not None else np.asarray(policy.act(dict(obs)))[:, None]
    chunk = np.asarray(out, dtype=np.float64)
    if chunk.ndim != 3 or chunk.shape[0] != policy.num_envs or chunk.shape[2] != ACTION_DIM:
        raise ConfigError(f"a policy chunk must have shape ({policy.num_envs}, H, {ACTION_DIM}), "
                          f"got {chunk.shape}")
    return chunk


def teacher_forced_chunks(policy: Policy, observations: Sequence[Mapping[str, np.ndarray]],
                          instructions: Sequence[Sequence[str]],
                          seeds: Sequence[int] | None = None,
                          steps: Sequence[int] | None = None) -> list[np.ndarray]:
    """The policy's chunk at every timestep of recorded episodes, ``(T, H, 16)`` each.

    Teacher forcing: at every step the policy is fed the episode's own
    observation (``observations[i][key][t]``, the keys it may see, with
    ``instructions[i][t]``), through the same chunk path a rollout uses, so
    its memory holds the recorded history. The episodes run
    ``policy.num_envs`` at a time, each env reset with its episode's seed
    (``seeds``, else unseeded); shorter ones are padded with their last
    observation (the padding is dropped). ``steps`` (one per episode) stops
    each pass early: the chunks of its first ``steps[i]`` timesteps only
    (none, and no pass, for 0), as a causal policy's chunk never depends on
    what comes after it.
    """
    def length(o: Mapping[str, np.ndarray]) -> int:
        return len(next(iter(o.values())))

    full = [length(o) for o in observations]
    lengths = full if steps is None else [min(f, int(n)) for f, n in
                                          zip(full, steps, strict=True)]
    out: list[np.ndarray] = [np.zeros((0, 0, ACTION_DIM)) for _ in observations]
    todo = [i for i, n in enumerate(lengths) if n > 0]
    n = policy.num_envs
    for k in range(0, len(todo), n):
        group = todo[k:k + n]
        rows_of = group + [group[0]] * (n - len(group))
        ends = [lengths[i] for i in group] + [1] * (n - len(group))
        if seeds is None:
            policy.reset()
        else:
            policy.reset(seeds=[seeds[i] for i in rows_of])
        chunks = []
        for t in range(max(ends)):
            rows = [min(t, end - 1) for end in ends]
            obs: dict[str, Any] = {key: np.stack([observations[i][key][r]
                                                  for i, r in zip(rows_of, rows, strict=True)])
                                   for key in observations[group[0]]}
            obs["instruction"] = tuple(instructions[i][r] for i, r in zip(rows_of, rows,
                                                                           strict=True))
            chunks.append(policy_chunk(policy, obs))
        stacked = np.stack(chunks, axis=1)  # (n, T, H, 16)
        for j, i in enumerate(group):
            out[i] = stacked[j, :lengths[i]]
    return out

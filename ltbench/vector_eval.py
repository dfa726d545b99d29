"""Evaluation in batches: a gymnasium vector env and the policy stepped together.

:func:`run_episodes_vector` runs the episodes of :func:`ltbench.runner.run_episodes`
(episode ``i`` on seed ``seed + i``, for the environment and the policy
alike, with the same per-episode options) on ``num_envs`` environments at
once, and yields the same :class:`~ltbench.types.EpisodeResult` records, in
episode order. Each environment takes the next episode when its current one
ends: it is reset alone, with that episode's seed and options, and the
policy's memory and random stream for that environment are reset with it
(``policy.reset(mask, seeds)``). Every policy in ltbench keeps its state and
its random stream per environment, so an episode is the one the sequential
runner plays. Bit for bit (the same ``sha256``) where a policy's arithmetic
for one environment does not depend on its neighbours: the expert, random,
and a learned policy run on one environment; a learned policy acting for
several at once rounds differently (CPU matrix products of a few rows round
differently from those of one, by ~1e-7), which leaves scores, stages and
step counts unchanged in the tests but not the hash.

Autoreset. Gymnasium 1.x vector envs reset a finished environment on the
*next* ``step`` by default (``NEXT_STEP``), with an unseeded reset. The
vector env here is built with ``autoreset_mode=DISABLED`` and resets a
finished environment itself, seeded, through ``reset(options={"reset_mask":
...})``; the final observation of an episode is then the one ``step``
returned. Once no episodes are left, an environment whose episode ended
repeats its last episode as filler, which is stepped but never reported,
until the last real episode ends (a disabled-autoreset vector env steps
every environment).

Timing differs from the sequential runner by construction: ``wall_s`` is
the episode's wall-clock time with its neighbours stepping beside it, and
each latency is that of one batched ``act`` call.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ltbench.errors import ConfigError
from ltbench.policy import Policy, make_policy
from ltbench.runner import StreamHash, make_env
from ltbench.types import EpisodeResult


@dataclass
class _Slot:
    """What one sub-environment is running: an episode, or filler (``index`` None)."""

    index: int | None
    seed: int
    options: dict[str, Any]
    hash: StreamHash = field(default_factory=StreamHash)
    latencies: list[float] = field(default_factory=list)
    steps: int = 0
    start: float = field(default_factory=time.perf_counter)


def make_vector_env(task: str, num_envs: int, *, mode: str = "language",
                    obs_mode: str = "state", **env_kwargs: Any) -> Any:
    """``num_envs`` copies of a task in a ``SyncVectorEnv`` without autoreset."""
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    factory = functools.partial(make_env, task, mode=mode, obs_mode=obs_mode, **env_kwargs)
    return SyncVectorEnv([factory for _ in range(num_envs)],
                         autoreset_mode=AutoresetMode.DISABLED)


def run_episodes_vector(
    task: str,
    policy: str,
    *,
    seed: int,
    episodes: int = 1,
    num_envs: int = 4,
    mode: str = "language",
    obs_mode: str = "state",
    perturb: str | None = None,
    env_kwargs: dict[str, Any] | None = None,
    policy_kwargs: dict[str, Any] | None = None,
    options: dict[str, Any] | None = None,
    configs: Sequence[int] | None = None,
    split: str | None = None,
) -> Iterator[EpisodeResult]:
    """Yield one :class:`EpisodeResult` per episode, in episode order, running
    ``min(num_envs, episodes)`` environments side by side (arguments as
    :func:`ltbench.runner.run_episodes`; no video)."""
    if configs is not None and len(configs) != episodes:
        raise ConfigError(f"configs has {len(configs)} entries for {episodes} episodes")
    if num_envs < 1:
        raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
    base = dict(options or {})
    if perturb is not None:
        base["perturbations"] = [perturb]

    def episode_options(i: int) -> dict[str, Any]:
        opts = dict(base)
        if configs is not None:
            opts["config"] = int(configs[i])
        elif split is not None:
            opts["split"] = split
        return opts

    envs = make_vector_env(task, min(num_envs, episodes), mode=mode, obs_mode=obs_mode,
                           **(env_kwargs or {}))
    try:
        pol = make_policy(policy, envs, seed=seed, **(policy_kwargs or {}))
        yield from _run(envs, pol, policy, mode, seed, episodes, episode_options)
    finally:
        envs.close()


def _run(envs: Any, pol: Policy, policy: str, mode: str, seed: int, episodes: int,
         episode_options: Any) -> Iterator[EpisodeResult]:
    n = envs.num_envs
    slots = [_Slot(i, seed + i, episode_options(i)) for i in range(n)]
    obs = _reset(envs, pol, slots, np.ones(n, bool), first=True)
    upcoming = iter(range(n, episodes))
    finished: dict[int, EpisodeResult] = {}
    emitted = 0
    while any(s.index is not None for s in slots):
        t0 = time.perf_counter()
        actions = pol.act(obs)
        latency = time.perf_counter() - t0
        for i, slot in enumerate(slots):
            slot.latencies.append(latency)
            slot.hash.action(actions[i])
        obs, _, terminated, truncated, infos = envs.step(actions)
        done = np.logical_or(terminated, truncated)
        for i, slot in enumerate(slots):
            slot.hash.obs(_row(obs, i))
            slot.steps += 1
            if done[i] and slot.index is not None:
                finished[slot.index] = _result(envs, i, slot, _info_row(infos, i), policy, mode)
        for i in map(int, np.flatnonzero(done)):
            nxt = next(upcoming, None)
            slots[i] = (_Slot(nxt, seed + nxt, episode_options(nxt)) if nxt is not None
                        else _Slot(None, slots[i].seed, slots[i].options))
        if done.any() and any(s.index is not None for s in slots):
            obs = _reset(envs, pol, slots, done)
        while emitted in finished:
            yield finished.pop(emitted)
            emitted += 1


def _reset(envs: Any, pol: Policy, slots: list[_Slot], mask: np.ndarray,
           first: bool = False) -> Any:
    """Reset the masked environments, each with its slot's seed and options, and
    the policy's memory of them; hash their first observations."""
    seeds: list[int | None] = [s.seed if m else None for s, m in zip(slots, mask, strict=True)]
    obs = None
    if first:  # every environment at once, then those whose options differ from the first's
        obs, _ = envs.reset(seed=seeds, options=dict(slots[0].options))
        mask = np.array([s.options != slots[0].options for s in slots])
    for i in map(int, np.flatnonzero(mask)):
        one = np.zeros(len(slots), bool)
        one[i] = True
        obs, _ = envs.reset(seed=seeds, options={**slots[i].options, "reset_mask": one})
    assert obs is not None, "reset an empty mask"
    pol.reset(np.array([s is not None for s in seeds]), seeds)
    for i, (slot, seed) in enumerate(zip(slots, seeds, strict=True)):
        if seed is not None:
            slot.hash.obs(_row(obs, i))
    return obs


def _row(obs: dict[str, Any], i: int) -> dict[str, Any]:
    """One environment's observation out of a batch."""
    return {k: v[i] for k, v in obs.items()}


def _info_row(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """One environment's ``info`` out of a vector env's (``key``/``_key`` arrays)."""
    out: dict[str, Any] = {}
    for key, value in infos.items():
        if key.startswith("_") or not infos.get(f"_{key}", np.zeros(i + 1, bool))[i]:
            continue
        out[key] = _info_row(value, i) if isinstance(value, dict) else value[i]
    return out


def _attr(envs: Any, name: str, i: int, default: Any) -> Any:
    try:
        return envs.get_attr(name)[i]
    except AttributeError:
        return default


def _result(envs: Any, i: int, slot: _Slot, info: dict[str, Any], policy: str,
            mode: str) -> EpisodeResult:
    assert slot.index is not None
    fired = list(info.get("fired", []))
    lat = np.array(slot.latencies) * 1e3
    return EpisodeResult(
        task=str(_attr(envs, "task_id", i, "")), config=int(_attr(envs, "config", i, 0) or 0),
        seed=slot.seed, score=float(info["score"]), success=bool(info["success"]),
        stages=list(info.get("stages", [])), fired=fired,
        recovered=[bool(f["recovered"]) for f in fired], steps=slot.steps,
        sha256=slot.hash.hexdigest(), mode=mode,
        split=str(_attr(envs, "split", i, "test")), policy=policy,
        wall_s=time.perf_counter() - slot.start,
        latency_ms_mean=float(lat.mean()), latency_ms_p95=float(np.percentile(lat, 95)),
        extra={"broken": info.get("broken")},
    )

"""Evaluation in batches: a gymnasium vector env and the policy stepped together.

:func:`run_episodes_vector` runs the episodes of :func:`ltbench.evaluation.rollout.run_episodes`
(episode ``i`` on seed ``seed + i``, for the environment and the policy
alike, with the same per-episode options) on ``num_envs`` environments at
once, and yields the same :class:`~ltbench.core.types.EpisodeResult` records, in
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
is reset to its last episode as filler, never reported, and marked idle
(:class:`ThreadedVectorEnv` ``idle``): it is not stepped again, and its
observation stays as the reset left it, until the last real episode ends.

Threads. :func:`make_vector_env`'s ``env_threads`` steps the environments
in a pool of threads (:class:`ThreadedVectorEnv`): MuJoCo's physics runs
outside Python's GIL, so on two cores the environments' steps overlap.
An episode does not depend on the thread count.

Timing differs from the sequential runner by construction: ``wall_s`` is
the episode's wall-clock time with its neighbours stepping beside it, and
each latency is that of one batched ``act`` call.

Expert-prefix episodes (:func:`run_prefix_episodes`, ``ltbench eval
--expert-prefix``; DESIGN 3.4 and 6). The takeover points are the memory
probe's closed-loop trials (:func:`ltbench.evaluation.takeover.takeover_plan`): the
aliasing audit's decisions in the noise-free expert's episodes of the same
seeds, and the start of each stage that holds one. The episode is reset
plainly, with its seed, and the scripted expert drives it, live, until the
rubric enters that stage: each step the policy is called on every
environment's observation as usual, and for an environment still in its
prefix the expert's action (``expert_action()``, the same call, in the same
loop, as the reset option ``{"prefix": "expert", "until_stage": k}``) is
stepped in place of the policy's. So the policy observes every step of the
prefix through its ``act`` path, in order, and its temporal state holds the
expert's history when it takes over, as in the probe's closed-loop trials
(a test checks the observations against the reset option's
``prefix_trajectory``). The reset option itself does not fit a batch: it
plays the whole prefix inside ``reset``, and feeding its observations to
the policy afterwards would step the memory of every other environment in
the batch as well. Driving it live also keeps the episode's time limit
counted from its first step, as for a full episode.

From the takeover the policy drives. With ``horizon="stage"`` (the
default) the episode ends when the policy completes the stage it took over
in (the rubric enters the next one), breaks a rule, runs out of the
stage's budget (:func:`ltbench.evaluation.takeover.stage_budget`: twice the expert's
steps in that stage, at least 5 s) or reaches the time limit: short
episodes that isolate one aliased decision, as DESIGN 3.4 describes them,
and the probe's closed-loop trial. With ``horizon="episode"`` the policy
drives to the episode's own end. Either way the score is the rubric's for
the whole episode (the prefix's milestones included), ``steps`` counts the
prefix, ``takeover_step`` says where the policy took over,
``takeover_completed`` whether it completed that stage,
``takeover_outcome`` how it ended (:meth:`ltbench.envs.base.LtbenchEnv.takeover_outcome`:
completed, wrong_branch, broken_rule or motor_failure), and the latency
figures cover the steps the policy drove.
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Unpack, cast

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode, SyncVectorEnv
from gymnasium.vector.utils import iterate

from ltbench.core.errors import ConfigError
from ltbench.core.policy import Policy, make_policy
from ltbench.core.types import EpisodeResult
from ltbench.evaluation.rollout import (
    Playing,
    Rollout,
    episode_options,
    episode_result,
    make_env,
    mode_of,
    obs_mode_of,
    reset_options,
)

if TYPE_CHECKING:
    from ltbench.evaluation.takeover import Takeover

HORIZONS = ("stage", "episode")
"""How long the policy drives an expert-prefix episode (module docstring)."""

PolicyArg = str | Callable[[Any, int], Policy]
"""A registered policy name, or ``build(vector_env, num_envs) -> Policy``."""


@dataclass(frozen=True)
class _Planned:
    """One episode to play: its seed, its reset options and its takeover."""

    seed: int
    options: dict[str, Any]
    takeover: Takeover | None = None


@dataclass
class _Slot:
    """What one sub-environment is running: an episode, or filler (``index`` None)."""

    index: int | None
    plan: _Planned
    run: Rollout = field(default_factory=Rollout)
    """The episode's record (steps, latencies, stream hash)."""
    takeover_step: int | None = None
    """The step at which the policy took over (``None``: not yet)."""
    completed: bool = False
    """Whether the policy completed the stage it took over in."""

    @property
    def seed(self) -> int:
        return self.plan.seed

    @property
    def in_prefix(self) -> bool:
        return self.plan.takeover is not None and self.takeover_step is None


def make_vector_env(task: str, num_envs: int, *, mode: str = "language",
                    obs_mode: str = "state", env_threads: int = 1, **env_kwargs: Any) -> Any:
    """``num_envs`` copies of a task in a :class:`ThreadedVectorEnv`, stepped
    in ``env_threads`` threads (more than one only for observations without
    images: a renderer's GL context belongs to the thread that made it)."""
    if env_threads < 1:
        raise ConfigError(f"env_threads must be >= 1, got {env_threads}")
    if env_threads > 1 and "rgb" in obs_mode:
        raise ConfigError("env_threads > 1 needs an observation without images, "
                          f"got obs_mode {obs_mode!r}")
    factory = functools.partial(make_env, task, mode=mode, obs_mode=obs_mode, **env_kwargs)
    return ThreadedVectorEnv([factory for _ in range(num_envs)], env_threads)


class _Prestepped(gym.Wrapper[Any, Any, Any, Any]):
    """An environment whose next ``step`` returns the result of a step taken
    ahead (:meth:`prestep`, in a worker thread), or, while it is idle, its
    last observation again without a step."""

    def __init__(self, env: gym.Env[Any, Any]) -> None:
        super().__init__(env)
        self.ready: tuple[Any, ...] | None = None
        self.last_obs: Any = None

    def reset(self, **kwargs: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kwargs)
        self.last_obs = obs
        return obs, info

    def prestep(self, action: Any, idle: bool) -> None:
        if idle:
            self.ready = (self.last_obs, 0.0, False, False, {})
        else:
            self.ready = self.env.step(action)
            self.last_obs = self.ready[0]

    def step(self, action: Any) -> tuple[Any, ...]:
        if self.ready is None:  # not stepped ahead: step now
            self.prestep(action, idle=False)
        ready, self.ready = self.ready, None
        assert ready is not None
        return ready


class ThreadedVectorEnv(SyncVectorEnv):
    """A ``SyncVectorEnv`` (autoreset disabled) whose environments take their
    steps in a pool of ``threads`` threads (one: in the calling thread), and
    skip them while they are marked ``idle``.

    MuJoCo's ``mj_step`` releases Python's GIL, so the physics of several
    environments runs on several cores while the policy still acts for the
    whole batch in the calling thread. Each environment is stepped by one
    thread with its own action, so an episode is the same, bit for bit, as in
    a ``SyncVectorEnv``; gymnasium's ``step`` then batches the results.

    ``idle[i]`` (set by the caller) marks an environment whose steps nobody
    reads, the episode loop's filler: it returns its last observation again,
    with no reward and no end, and costs no physics."""

    def __init__(self, env_fns: Sequence[Callable[[], Any]], threads: int) -> None:
        super().__init__([functools.partial(_prestepped, f) for f in env_fns],
                         autoreset_mode=AutoresetMode.DISABLED)
        self.threads = threads
        self.idle = np.zeros(self.num_envs, bool)
        self._prestepped = cast(list[_Prestepped], self.envs)
        self._pool = (ThreadPoolExecutor(threads, thread_name_prefix="ltbench-env")
                      if threads > 1 and self.num_envs > 1 else None)

    def step(self, actions: Any) -> Any:
        steps = list(zip(self._prestepped, iterate(self.action_space, actions),
                         self.idle.tolist(), strict=True))
        if self._pool is None:
            _step_all(steps)
        else:  # one task a thread, each a run of environments: few hand-overs of the GIL
            share = -(-len(steps) // self.threads)
            list(self._pool.map(_step_all, [steps[k: k + share]
                                            for k in range(0, len(steps), share)]))
        return super().step(actions)

    def close_extras(self, **kwargs: Any) -> None:
        if self._pool is not None:
            self._pool.shutdown()
        super().close_extras(**kwargs)


def _step_all(steps: Sequence[tuple[_Prestepped, Any, bool]]) -> None:
    for env, action, idle in steps:
        env.prestep(action, idle)


def _prestepped(make: Callable[[], Any]) -> _Prestepped:
    return _Prestepped(make())


def run_episodes_vector(
    task: str,
    policy: PolicyArg,
    *,
    seed: int,
    episodes: int = 1,
    num_envs: int = 4,
    env_threads: int = 1,
    configs: Sequence[int] | None = None,
    split: str | None = None,
    **how: Unpack[Playing],
) -> Iterator[EpisodeResult]:
    """Yield one :class:`EpisodeResult` per episode, in episode order, running
    ``min(num_envs, episodes)`` environments side by side (arguments as
    :func:`ltbench.evaluation.rollout.run_episodes`; no video). ``policy`` may also be a
    builder, ``build(vector_env, num_envs)``, of a policy that is not
    registered (``policy_kwargs`` are then not used). ``env_threads`` > 1
    steps the environments in that many threads (:class:`ThreadedVectorEnv`)."""
    per_episode = episode_options(episodes, reset_options(how), configs=configs, split=split)
    planned = [_Planned(seed + i, opts) for i, opts in enumerate(per_episode)]
    yield from _play(task, policy, planned, how, seed=seed, num_envs=num_envs,
                     env_threads=env_threads)


def run_prefix_episodes(
    task: str,
    policy: PolicyArg,
    plan: Sequence[Takeover],
    *,
    num_envs: int = 4,
    env_threads: int = 1,
    horizon: str = "stage",
    **how: Unpack[Playing],
) -> Iterator[EpisodeResult]:
    """Yield one expert-prefix episode per takeover of ``plan``
    (:func:`ltbench.evaluation.takeover.takeover_plan`), in plan order (module docstring).

    Each runs on its takeover's seed and configuration; the policy's root
    seed is the first takeover's. ``horizon`` is ``stage`` (the episode ends
    with the stage the policy took over in) or ``episode``. Each result's
    ``extra`` holds ``prefix`` (``"expert"``), ``takeover_stage``,
    ``takeover_step``, ``takeover_completed`` and ``takeover_outcome``. ``env_kwargs`` should give
    the ``control_hz`` the plan was made at; ``env_threads`` as in
    :func:`run_episodes_vector`.
    """
    if horizon not in HORIZONS:
        raise ConfigError(f"horizon must be one of {', '.join(HORIZONS)}, got {horizon!r}")
    if not plan:
        raise ConfigError("the expert-prefix plan is empty: no aliased decision points "
                          "in the expert's episodes of these seeds")
    base = reset_options(how)
    planned = [_Planned(t.seed, base if t.config is None else {**base, "config": t.config}, t)
               for t in plan]
    yield from _play(task, policy, planned, how, seed=plan[0].seed, num_envs=num_envs,
                     env_threads=env_threads, horizon=horizon)


def _play(task: str, policy: PolicyArg, plan: list[_Planned], how: Playing, *, seed: int,
          num_envs: int, env_threads: int, horizon: str = "stage",
          ) -> Iterator[EpisodeResult]:
    if num_envs < 1:
        raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
    mode = mode_of(how)
    envs = make_vector_env(task, min(num_envs, len(plan)), mode=mode, obs_mode=obs_mode_of(how),
                           env_threads=env_threads, **(how.get("env_kwargs") or {}))
    try:
        if isinstance(policy, str):
            pol = make_policy(policy, envs, seed=seed, **(how.get("policy_kwargs") or {}))
            name = policy
        else:
            pol = policy(envs, envs.num_envs)
            name = pol.metadata.name
        yield from _Loop(envs, pol, name, mode, plan, horizon).run()
    finally:
        envs.close()


class _Loop:
    """The batched episode loop: slots refilled from ``plan`` as episodes end."""

    def __init__(self, envs: Any, pol: Policy, policy: str, mode: str, plan: list[_Planned],
                 horizon: str) -> None:
        self.envs, self.pol, self.policy, self.mode = envs, pol, policy, mode
        self.plan, self.horizon = plan, horizon

    def run(self) -> Iterator[EpisodeResult]:
        envs, n = self.envs, self.envs.num_envs
        slots = [_Slot(i, self.plan[i]) for i in range(n)]
        obs = self._reset(slots, np.ones(n, bool), first=True)
        upcoming = iter(range(n, len(self.plan)))
        finished: dict[int, EpisodeResult] = {}
        emitted = 0
        while any(s.index is not None for s in slots):
            t0 = time.perf_counter()
            actions = np.array(self.pol.act(obs))
            latency = time.perf_counter() - t0
            for i, slot in enumerate(slots):
                if slot.in_prefix:  # the policy observed; the expert drives
                    actions[i] = _base_env(envs, i).expert_action()
                    slot.run.acted(actions[i], None)
                else:
                    slot.run.acted(actions[i], latency)
            obs, _, terminated, truncated, infos = envs.step(actions)
            done = np.logical_or(terminated, truncated)
            for i, slot in enumerate(slots):
                slot.run.stepped(_row(obs, i))
                if slot.plan.takeover is not None:
                    done[i] |= self._track(i, slot, bool(done[i]))
                if done[i] and slot.index is not None:
                    finished[slot.index] = self._result(i, slot, _info_row(infos, i))
            for i in map(int, np.flatnonzero(done)):
                nxt = next(upcoming, None)
                slots[i] = (_Slot(nxt, self.plan[nxt]) if nxt is not None
                            else _Slot(None, slots[i].plan))
                envs.idle[i] = nxt is None  # filler: reset, never stepped again
            if done.any() and any(s.index is not None for s in slots):
                obs = self._reset(slots, done)
            while emitted in finished:
                yield finished.pop(emitted)
                emitted += 1

    def _track(self, i: int, slot: _Slot, done: bool) -> bool:
        """Follow an expert-prefix episode after a step: the takeover, then the
        policy's stage; ``True`` when the horizon ends the episode."""
        takeover = slot.plan.takeover
        assert takeover is not None
        result = _base_env(self.envs, i).result
        if slot.takeover_step is None:
            if result.stage >= takeover.stage:
                slot.takeover_step = slot.run.steps
                _base_env(self.envs, i).begin_takeover()
            elif done and slot.index is not None:
                raise RuntimeError(
                    f"the expert did not reach stage {takeover.stage_name!r} on seed "
                    f"{slot.seed} (stopped at {result.stage_name!r} after {slot.run.steps} "
                    "steps)")
            return False
        slot.completed |= result.stage > takeover.stage
        return self.horizon == "stage" and (
            slot.completed or slot.run.steps - slot.takeover_step >= takeover.budget)

    def _reset(self, slots: list[_Slot], mask: np.ndarray, first: bool = False) -> Any:
        """Reset the masked environments, each with its slot's seed and options,
        and the policy's memory of them; hash their first observations."""
        envs = self.envs
        seeds: list[int | None] = [s.seed if m else None
                                   for s, m in zip(slots, mask, strict=True)]
        obs = None
        if first:  # every environment at once, then those whose options differ from the first's
            obs, _ = envs.reset(seed=seeds, options=dict(slots[0].plan.options))
            mask = np.array([s.plan.options != slots[0].plan.options for s in slots])
        for i in map(int, np.flatnonzero(mask)):
            one = np.zeros(len(slots), bool)
            one[i] = True
            obs, _ = envs.reset(seed=seeds, options={**slots[i].plan.options, "reset_mask": one})
        assert obs is not None, "reset an empty mask"
        self.pol.reset(np.array([s is not None for s in seeds]), seeds)
        for i, (slot, seed) in enumerate(zip(slots, seeds, strict=True)):
            if seed is not None:
                slot.run.hash.obs(_row(obs, i))
                takeover = slot.plan.takeover
                if takeover is not None and _base_env(envs, i).result.stage >= takeover.stage:
                    slot.takeover_step = 0  # a takeover at the start: no prefix
                    _base_env(envs, i).begin_takeover()
        return obs

    def _result(self, i: int, slot: _Slot, info: dict[str, Any]) -> EpisodeResult:
        assert slot.index is not None
        slot.run.info = info
        result = episode_result(_base_env(self.envs, i), slot.run, slot.seed, self.policy,
                                self.mode)
        takeover = slot.plan.takeover
        if takeover is not None:
            outcome = _base_env(self.envs, i).takeover_outcome(takeover.stage_name,
                                                                slot.completed)
            result.extra.update(prefix="expert", takeover_stage=takeover.stage_name,
                                takeover_step=slot.takeover_step,
                                takeover_completed=slot.completed, takeover_outcome=outcome)
        return result


def _base_env(envs: Any, i: int) -> Any:
    """The ``i``-th environment itself (the expert reads its simulator state)."""
    return envs.envs[i].unwrapped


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

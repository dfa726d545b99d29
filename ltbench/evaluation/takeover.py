"""Expert-prefix takeovers: the scripted expert drives an episode to the start
of a stage holding an aliased decision (:mod:`ltbench.evaluation.decisions`)
and the policy takes over there, its memory holding the expert's history.

A takeover plan (:func:`takeover_plan`, :func:`prefix_plan`) lists them
over the expert's episodes of the evaluation seeds: one :class:`Takeover`
per episode and decision stage (``all``), the first or last such stage, or
a stage named outright. ``ltbench eval --expert-prefix`` and a sweep's
``prefix`` rule play them as scored episodes
(:func:`ltbench.evaluation.vector.run_prefix_episodes`); the memory probe's
closed loop plays them as trials.

Closed loop (``ltbench probe --closed-loop``). For each episode and each
stage holding one of its decisions, the expert prefix (``options={"prefix":
"expert", "until_stage": k}``, DESIGN 3.4) drives the same seed to the start
of stage ``k``; the policy is fed the prefix's observations (its memory
holds the expert's history) and then drives. The trial is *right* when the
next stage is reached without a broken rule, *wrong* when a rule breaks
(Relay: the wrong pad or the button out of turn), and a *timeout* after
twice the expert's steps in that stage (at least 5 s, :func:`stage_budget`)
or at the episode's end.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import Policy, batch_obs
from ltbench.evaluation.decisions import Decision, ProbeSet, collect_episodes, probe_runs

CLOSED_LOOP_FACTOR = 2.0
"""A closed-loop trial may take this many times the expert's steps in its stage..."""
CLOSED_LOOP_MIN_S = 5.0
"""... and at least this many seconds."""

PolicyBuilder = Callable[[Any, int], Policy]
"""``build(env, num_envs) -> policy``: the env is the probe's, in the policy's
observation mode (a learned policy without checkpoint takes its shapes from
it; the expert drives it in closed loop)."""


# ---------------------------------------------------------------- closed loop
@dataclass(frozen=True)
class ClosedLoopTrial:
    episode: int
    stage: int
    takeover_step: int
    outcome: str
    """``right``, ``wrong`` or ``timeout``."""
    steps: int

    @property
    def correct(self) -> bool:
        return self.outcome == "right"


def decision_stages(probe_set: ProbeSet) -> list[tuple[int, int]]:
    """``(episode, stage)`` of each stage that holds one of an episode's
    decisions, in episode then stage order: the closed-loop trials, and the
    takeover points of expert-prefix episodes (:func:`takeover_plan`)."""
    return sorted({(d.episode, d.stage) for d in probe_set.decisions})


def stage_budget(probe_set: ProbeSet, episode: int, stage: int) -> int:
    """The steps a policy that took over at the start of ``stage`` may take to
    complete it: :data:`CLOSED_LOOP_FACTOR` times the expert's steps in that
    stage of ``episode``, and at least :data:`CLOSED_LOOP_MIN_S` seconds."""
    expert_steps = int((probe_set.episodes[episode].trajectory.stage == stage).sum())
    return max(round(CLOSED_LOOP_FACTOR * expert_steps),
               round(CLOSED_LOOP_MIN_S * probe_set.control_hz))


def closed_loop(probe_set: ProbeSet, build: PolicyBuilder, *, obs_mode: str,
                env: Any = None) -> list[ClosedLoopTrial]:
    """One trial per episode and decision stage (module docstring)."""
    import ltbench

    trials = decision_stages(probe_set)
    own_env = env is None
    env = env if env is not None else ltbench.make(
        probe_set.task, obs_mode=obs_mode, control_hz=probe_set.control_hz, mode=probe_set.mode)
    try:
        policy = build(env, 1)
        return [_trial(env, policy, probe_set, ep, stage) for ep, stage in trials]
    finally:
        if own_env:
            env.close()


def _trial(env: Any, policy: Policy, probe_set: ProbeSet, ep: int, stage: int,
           ) -> ClosedLoopTrial:
    episode = probe_set.episodes[ep]
    options: dict[str, Any] = {"prefix": "expert", "until_stage": int(stage)}
    if episode.config is not None:
        options["config"] = episode.config
    budget = stage_budget(probe_set, ep, stage)
    obs, info = env.reset(seed=episode.seed, options=options)
    base = env.unwrapped
    policy.reset(seeds=[episode.seed])
    for prefix_obs in base.prefix_trajectory["observations"]:
        policy.act(batch_obs(prefix_obs))  # the expert's history into the policy's memory
    takeover, outcome, steps = int(base.step_count), "timeout", 0
    while steps < budget:
        obs, _, terminated, truncated, info = env.step(policy.act(batch_obs(obs))[0])
        steps += 1
        if info.get("broken") is not None:
            outcome = "wrong"
            break
        if int(info["stage"]) > stage:
            outcome = "right"
            break
        if terminated or truncated:
            break
    return ClosedLoopTrial(ep, stage, takeover, outcome, steps)


# ------------------------------------------------------------- expert prefix
TAKEOVER_RULES = ("all", "first", "last")
"""Which decision stages of an episode get an expert-prefix episode:
every one, the first or the last (or a stage named outright)."""


@dataclass(frozen=True)
class Takeover:
    """One expert-prefix episode: the expert drives ``seed`` (under ``config``)
    to the start of ``stage``, and the policy takes over there."""

    seed: int
    config: int | None
    stage: int
    stage_name: str
    step: int
    """The first step of ``stage`` in the noise-free expert's episode: the
    step at which the policy takes over."""
    budget: int
    """The steps the policy gets to complete the stage (:func:`stage_budget`)."""
    decision: int | None
    """The stage's first decision step (``None``: a stage named without one)."""
    distance: int | None
    """That decision's disambiguation distance (``None``: never, or no decision)."""


def prefix_plan(task: str, seeds: Sequence[int], *, control_hz: float, mode: str = "language",
                which: str = "all", configs: Sequence[int] | None = None,
                split: str = "test", workers: int = 1) -> list[Takeover]:
    """:func:`takeover_plan` over the noise-free expert's episodes of
    ``seeds`` (recorded in ``workers`` processes,
    :func:`~ltbench.evaluation.decisions.collect_episodes`):
    under ``configs`` (one per seed) when given, else under the
    configurations the probe draws from ``split``
    (:func:`~ltbench.evaluation.decisions.probe_runs`)."""
    from ltbench.core.registry import task_id

    full_id = task_id(task)
    if configs is not None:
        if len(configs) != len(seeds):
            raise ConfigError(f"configs has {len(configs)} entries for {len(seeds)} seeds")
        runs: list[tuple[int, int | None]] = [(int(s), int(c))
                                              for s, c in zip(seeds, configs, strict=True)]
    else:
        runs = probe_runs(full_id, mode, seeds, split=split)
    episodes = collect_episodes(full_id, runs, control_hz=control_hz, mode=mode,
                                workers=workers)
    return takeover_plan(ProbeSet.from_episodes(full_id, mode, control_hz, episodes), which)


def takeover_plan(probe_set: ProbeSet, which: str = "all") -> list[Takeover]:
    """The expert-prefix episodes of ``probe_set``'s episodes, in episode then
    stage order: one per episode and stage holding a decision
    (:func:`decision_stages`, the closed loop's trials) with ``which="all"``,
    its first or last such stage with ``first`` or ``last``, or, given a
    stage name, that stage in every episode (whether or not it holds a
    decision: DESIGN 3.4's ``until_stage``)."""
    names = probe_set.stage_names
    if which not in TAKEOVER_RULES and which not in names:
        raise UnknownNameError("expert-prefix rule or stage", which, [*TAKEOVER_RULES, *names],
                               where=probe_set.task)
    held: dict[int, list[int]] = defaultdict(list)
    for ep, stage in decision_stages(probe_set):
        held[ep].append(stage)
    first: dict[tuple[int, int], Decision] = {}
    for decision in probe_set.decisions:  # in episode and time order
        first.setdefault((decision.episode, decision.stage), decision)
    plan = []
    for ep, episode in enumerate(probe_set.episodes):
        stages = ([names.index(which)] if which not in TAKEOVER_RULES else
                  {"all": held[ep], "first": held[ep][:1], "last": held[ep][-1:]}[which])
        for stage in stages:
            entered = np.flatnonzero(episode.trajectory.stage >= stage)
            if not entered.size:
                raise ConfigError(f"the expert never reaches stage {names[stage]!r} of "
                                  f"{probe_set.task} on seed {episode.seed}")
            d = first.get((ep, stage))
            plan.append(Takeover(
                seed=episode.seed, config=episode.config, stage=stage, stage_name=names[stage],
                step=int(entered[0]), budget=stage_budget(probe_set, ep, stage),
                decision=None if d is None else d.timestep,
                distance=None if d is None else d.distance))
    return plan

"""The memory probe's held-out expert episodes and their aliased decisions:
what :mod:`ltbench.evaluation.probe` scores a policy at, and where the
expert-prefix takeovers (:mod:`ltbench.evaluation.takeover`) hand over.

Episodes. Noise-free expert episodes on evaluation seeds (``--seed``, from
:data:`ltbench.core.seeds.EVAL_SEED_START`, which collection never uses), recorded
in ``obs_mode="privileged"`` (the images a camera policy reads are rendered
beside them). Tasks with several configurations use those of the ``test``
split, which training never draws: in ``one_shot`` mode every seed is run
under ``--configs`` evenly spaced test configurations, the same layout under
different targets (as ``ltbench audit`` does), so the audit's
cross-configuration pairs appear; in ``language`` mode each seed takes the
next test configuration in turn. Each episode is also an
:class:`ltbench.evaluation.aliasing.Trajectory`, built exactly as
:func:`ltbench.evaluation.aliasing.collect_expert_trajectories` builds it (a test checks
that both agree).

Decisions. The audit's pair finder (:func:`ltbench.evaluation.aliasing.matched_pairs`,
its tolerances and its :data:`~ltbench.evaluation.aliasing.ACTION_THRESHOLD` on
:func:`~ltbench.evaluation.aliasing.chunk_difference`) gives every pair of timesteps
whose observations match while the expert's next chunks differ. A pair is
kept when the privileged ``hidden`` state differs between its two sides
(more than :data:`~ltbench.evaluation.aliasing.HIDDEN_TOLERANCE`: that difference is
what memory must supply) and when the two sides' expert futures still
differ by more than the threshold over :data:`BRANCH_SECONDS` (2 s): a
change of plan, not a turn taken one step earlier. At 5 Hz the audit's
0.5 s chunk is two steps, and one step of timing at a turn already differs
by 0.28: Relay's descents onto pad A before and after the tap on B pair up
that way, and their futures differ by only 0.19 over 2 s, while the aliased
rise from pad A (to B, or to the button) differs by 0.96 to 1.07. Pairs left
out are counted (``same_hidden``, ``transient``). The kept pairs are then
matched greedily, closest observations first (ties: largest action
difference), so that each timestep is in at most one pair: a timestep that
matches both the other branch's twin and that twin's neighbour counts once.
Each matched pair gives two *decisions*, one from each side, each with the
other side as its *alternative*: both branches are scored equally often.

Distance. Each decision's *disambiguation distance* is how far back, in
timesteps, the evidence lies that tells the expert's history from the
alternative's: the steps back to the latest observation of the history that
no time-warped alignment of the two histories can match (audit matching
rule; :func:`disambiguation_distance`). The alignment lets one side run a
step or a few faster or slower, or wait a step longer, than the other: two
branches that do the same thing a little out of step are not told apart by
that, since such timing differs as much within a branch. (Comparing the
histories in lockstep, offset by offset, put every Gear Bot decision at
distance 1 at 5 Hz, where the flip that tells side A from side B lies
hundreds of steps back.) The start is itself an event: a history that
aligns back to its first step, while the other's goes on further back,
differs there. A policy with context length ``L`` (the current
observation and ``L - 1`` before it) holds the evidence when the distance
is below ``L``. Two histories that align back to both starts have no
distance (``never``). The last change of
``hidden`` would be the natural
*event*, but it does not say what a policy can see: in Relay the last
change before both aliased decisions is a tap on pad A, the same-looking
event on both branches.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ltbench.core.errors import ConfigError
from ltbench.core.types import CAMERAS

if TYPE_CHECKING:

    from ltbench.evaluation import aliasing  # imported where used: it pulls in scipy

CHUNK_SECONDS = 0.5
"""The audit's chunk length, in seconds: decisions and scores use it."""
BRANCH_SECONDS = 2.0
"""How far ahead the two sides' expert futures must still differ (by more
than the audit threshold) for a pair to be a decision between branches."""
DEFAULT_CONFIGS = 4
"""Held-out configurations per seed in ``one_shot`` mode."""


# ------------------------------------------------------------------ episodes
@dataclass(frozen=True)
class ProbeEpisode:
    """One recorded expert episode: what the audit compares and what a policy sees."""

    trajectory: aliasing.Trajectory
    obs: dict[str, np.ndarray]
    """Per observation key but ``instruction``, ``(T, ...)``: privileged keys,
    and ``rgb_<camera>`` when recorded for a camera policy."""
    config: int | None
    """The configuration passed at reset (``None``: the task's own)."""

    @property
    def seed(self) -> int:
        return self.trajectory.seed

    def __len__(self) -> int:
        return len(self.trajectory)


def collect_episodes(task: str, runs: Sequence[tuple[int, int | None]], *,
                     control_hz: float, mode: str = "language", images: bool = False,
                     chunk_seconds: float = CHUNK_SECONDS,
                     workers: int = 1) -> list[ProbeEpisode]:
    """Record the noise-free expert once per ``(seed, config)``.

    The trajectories are those of
    :func:`~ltbench.evaluation.aliasing.collect_expert_trajectories`; ``images`` adds
    the four cameras' frames (``rgb_<camera>``, at the env's ``image_size``).
    With ``workers > 1`` the episodes are recorded in a ``spawn`` process
    pool (each worker builds one env), in the same order and with the same
    content: a long task's held-out episodes (Gear Bot's are about 300 s of
    simulated time each) dominate a probe's wall time.
    """
    from ltbench.core.registry import task_id
    from ltbench.evaluation import aliasing

    full_id = task_id(task)
    if chunk_seconds <= 0:
        raise ConfigError(f"chunk_seconds must be > 0, got {chunk_seconds}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    steps = aliasing.chunk_steps_for(control_hz, chunk_seconds)
    job = (full_id, float(control_hz), mode, steps, images)
    if workers == 1 or len(runs) < 2:
        env = _probe_env(job)
        try:
            return [_record(env, full_id, int(seed), config, steps, images)
                    for seed, config in runs]
        finally:
            env.close()
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")
    with ctx.Pool(min(workers, len(runs)), initializer=_init_recorder,
                  initargs=(job, os.getpid())) as pool:
        return pool.map(_record_in_worker, [(int(s), c) for s, c in runs], chunksize=1)


_RECORDER: tuple[Any, tuple[Any, ...]] | None = None


def _probe_env(job: tuple[Any, ...]) -> Any:
    import ltbench

    full_id, control_hz, mode, _, _ = job
    return ltbench.make(full_id, obs_mode="privileged", control_hz=control_hz, mode=mode)


def _init_recorder(job: tuple[Any, ...], parent: int) -> None:
    from ltbench.core.processes import die_with_parent

    global _RECORDER
    _RECORDER = (_probe_env(job), job)
    die_with_parent(parent)


def _record_in_worker(run: tuple[int, int | None]) -> ProbeEpisode:
    assert _RECORDER is not None, "the recorder pool was not initialised"
    env, (full_id, _, _, steps, images) = _RECORDER
    return _record(env, full_id, run[0], run[1], steps, images)


def _record(env: Any, task: str, seed: int, config: int | None, chunk_steps: int,
            images: bool) -> ProbeEpisode:
    from ltbench.evaluation import aliasing

    base = env.unwrapped
    obs, info = env.reset(seed=seed, options=None if config is None else {"config": config})
    frames: list[dict[str, Any]] = []
    stages, actions = [], []
    while True:
        action = np.asarray(base.expert_action(), dtype=np.float64)
        if images:
            size = int(base.image_size)
            obs = {**obs, **{f"rgb_{c}": base.render_camera(c, size, size) for c in CAMERAS}}
        frames.append(obs)
        stages.append(int(info["stage"]))
        actions.append(action)
        obs, _, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    trajectory = aliasing.Trajectory(
        task=task, seed=seed,
        features=np.stack([aliasing.flatten_observation(f, with_hidden=False) for f in frames]),
        hidden=np.stack([np.asarray(f["hidden"], dtype=np.float64).ravel() for f in frames]),
        stage=np.asarray(stages, dtype=np.int64), actions=np.stack(actions),
        stage_names=tuple(base.stage_names),
        instructions=tuple(str(f["instruction"]) for f in frames), chunk_steps=chunk_steps,
    )
    arrays = {k: np.stack([np.asarray(f[k]) for f in frames]) for k in frames[0]
              if k != "instruction"}
    return ProbeEpisode(trajectory, arrays, config)


def probe_runs(task: str, mode: str, seeds: Sequence[int], configs: int = DEFAULT_CONFIGS,
               split: str = "test") -> list[tuple[int, int | None]]:
    """The ``(seed, config)`` of each held-out episode (module docstring);
    ``split`` names another split to draw the configurations from."""
    from ltbench.core.registry import load_attr, task_spec

    if configs < 1:
        raise ConfigError(f"configs must be >= 1, got {configs}")
    env_cls = load_attr(task_spec(task).entry_point)
    if not hasattr(env_cls, "config_ids"):
        return [(int(s), None) for s in seeds]
    ids = tuple(env_cls.config_ids(split))
    if mode == "one_shot":
        chosen = ids[:: max(1, len(ids) // configs)][:configs]
        return [(int(s), int(c)) for s in seeds for c in chosen]
    return [(int(s), int(ids[i % len(ids)])) for i, s in enumerate(seeds)]


# ----------------------------------------------------------------- decisions
@dataclass(frozen=True)
class Decision:
    """One aliased decision: a timestep, its alternative and its distance."""

    episode: int
    timestep: int
    stage: int
    alt_episode: int
    alt_timestep: int
    alt_stage: int
    distance: int | None
    """Timesteps back to the evidence (:func:`disambiguation_distance`; ``None``: never)."""
    position_deviation_m: float
    action_difference: float


@dataclass(frozen=True)
class ProbeSet:
    """Held-out expert episodes and their aliased decisions."""

    task: str
    mode: str
    control_hz: float
    episodes: tuple[ProbeEpisode, ...]
    decisions: tuple[Decision, ...]
    left_out: dict[str, int]
    """Aliased pairs left out: ``same_hidden`` (``hidden`` does not tell them
    apart), ``transient`` (the two futures come back together)."""

    @property
    def chunk_steps(self) -> int:
        return self.episodes[0].trajectory.chunk_steps

    @property
    def stage_names(self) -> tuple[str, ...]:
        return self.episodes[0].trajectory.stage_names

    @classmethod
    def collect(cls, task: str, seeds: Sequence[int], *, control_hz: float,
                mode: str = "language", configs: int = DEFAULT_CONFIGS,
                images: bool = False, action_threshold: float | None = None,
                workers: int = 1) -> ProbeSet:
        """Record the episodes (:func:`probe_runs`, ``workers`` processes) and
        find their decisions."""
        from ltbench.core.registry import task_id

        full_id = task_id(task)
        episodes = collect_episodes(full_id, probe_runs(full_id, mode, seeds, configs),
                                    control_hz=control_hz, mode=mode, images=images,
                                    workers=workers)
        return cls.from_episodes(full_id, mode, control_hz, episodes, action_threshold)

    @classmethod
    def from_episodes(cls, task: str, mode: str, control_hz: float,
                      episodes: Sequence[ProbeEpisode],
                      action_threshold: float | None = None) -> ProbeSet:
        if not episodes:
            raise ConfigError("the probe needs at least one episode")
        branch_steps = max(episodes[0].trajectory.chunk_steps, round(BRANCH_SECONDS * control_hz))
        decisions, left_out = find_decisions([e.trajectory for e in episodes],
                                             branch_steps=branch_steps,
                                             action_threshold=action_threshold)
        return cls(task, mode, float(control_hz), tuple(episodes), tuple(decisions), left_out)


def find_decisions(trajectories: Sequence[aliasing.Trajectory], *, branch_steps: int,
                   action_threshold: float | None = None,
                   ) -> tuple[list[Decision], dict[str, int]]:
    """The aliased decisions of trajectories (module docstring), in episode and
    time order, and how many aliased pairs were left out and why
    (``same_hidden``, ``transient``). ``action_threshold`` defaults to the
    audit's."""
    from ltbench.evaluation import aliasing

    if action_threshold is None:
        action_threshold = aliasing.ACTION_THRESHOLD
    if action_threshold < 0:
        raise ConfigError(f"action_threshold must be >= 0, got {action_threshold}")
    if branch_steps < 1:
        raise ConfigError(f"branch_steps must be >= 1, got {branch_steps}")
    pairs = aliasing.matched_pairs(trajectories, with_hidden=False)
    aliased = pairs.select(pairs.action_difference > action_threshold)
    sides = list(zip(aliased.trajectory, aliased.timestep, strict=True))
    hidden_gap = np.array([
        np.abs(trajectories[a].hidden[ta] - trajectories[b].hidden[tb]).max(initial=0.0)
        for (a, b), (ta, tb) in sides])
    future_gap = np.array([
        _future_difference(trajectories[a], int(ta), trajectories[b], int(tb), branch_steps)
        for (a, b), (ta, tb) in sides])
    differs = hidden_gap > aliasing.HIDDEN_TOLERANCE
    persists = future_gap > action_threshold
    kept = aliased.select(differs & persists)
    order = np.lexsort((kept.timestep[:, 1], kept.trajectory[:, 1], kept.timestep[:, 0],
                        kept.trajectory[:, 0], -kept.action_difference,
                        kept.max_position_deviation_m))
    layout = trajectories[0].layout(with_hidden=False)
    used: set[tuple[int, int]] = set()
    decisions = []
    for k in order:  # greedy matching: the closest pairs first, each timestep once
        ends = [(int(kept.trajectory[k, s]), int(kept.timestep[k, s])) for s in (0, 1)]
        if ends[0] in used or ends[1] in used:
            continue
        used.update(ends)
        for (ep, t), (alt_ep, alt_t) in (ends, ends[::-1]):
            a, b = trajectories[ep], trajectories[alt_ep]
            decisions.append(Decision(
                episode=ep, timestep=t, stage=int(a.stage[t]), alt_episode=alt_ep,
                alt_timestep=alt_t, alt_stage=int(b.stage[alt_t]),
                distance=disambiguation_distance(a, t, b, alt_t, layout),
                position_deviation_m=float(kept.max_position_deviation_m[k]),
                action_difference=float(kept.action_difference[k]),
            ))
    decisions.sort(key=lambda d: (d.episode, d.timestep))
    left_out = {"same_hidden": int((~differs).sum()), "transient": int((differs & ~persists).sum())}
    return decisions, left_out


def _future_difference(a: aliasing.Trajectory, ta: int, b: aliasing.Trajectory, tb: int,
                       steps: int) -> float:
    """:func:`~ltbench.evaluation.aliasing.chunk_difference` of the next ``steps`` expert
    actions of the two sides (each padded with its episode's last action)."""
    from ltbench.evaluation import aliasing

    ia = np.minimum(ta + np.arange(steps), len(a) - 1)
    ib = np.minimum(tb + np.arange(steps), len(b) - 1)
    return float(aliasing.chunk_difference(a.actions[ia], b.actions[ib]))


def disambiguation_distance(a: aliasing.Trajectory, ta: int, b: aliasing.Trajectory, tb: int,
                            layout: aliasing.FeatureLayout | None = None) -> int | None:
    """How many steps back from ``(a, ta)`` the evidence that tells it from
    ``(b, tb)`` lies: ``ta - i`` for the latest step ``i`` of ``a``'s
    history that no time-warped alignment of the two histories can match.

    The alignment is dynamic time warping run backwards from the decision
    pair: a pair of steps ``(i, j)`` is *aligned* when their observations
    match (audit matching rule, instruction included) and it is reached from
    an aligned pair one step later on either history or both
    (``(i + 1, j)``, ``(i, j + 1)``, ``(i + 1, j + 1)``), starting from
    ``(ta, tb)``, and the two sides stay within :data:`DTW_SLACK_STEPS`
    plus :data:`DTW_SLACK_FRACTION` of the lag of each other. So one side
    may run a little faster or slower than the other, or wait a step longer,
    without that counting as evidence: only an observation of ``a`` that
    nothing of ``b``'s history can stand beside in order does. When the
    alignment reaches ``a``'s first step, the start is the event
    (``ta + 1``) unless it aligns with ``b``'s first step too, where the two
    histories never differ (``None``).
    """
    from ltbench.evaluation import aliasing

    layout = layout or a.layout(with_hidden=False)
    same_text = _instruction_match(a.instructions, b.instructions)
    # the aligned columns lo..hi of b (``reachable``) one row later; the
    # decision pair itself stands for the row after ``ta``
    lo, hi = tb, tb
    reachable = np.ones(1, dtype=bool)
    for i in range(ta, -1, -1):
        lag = ta - i
        band = DTW_SLACK_STEPS + int(DTW_SLACK_FRACTION * lag)
        new_lo = max(0, tb - lag - band)
        top = min(hi, tb - lag + band)
        if top < new_lo:
            return lag
        match = aliasing.match_features(
            np.broadcast_to(a.features[i], (top - new_lo + 1, layout.size)),
            b.features[new_lo: top + 1], layout).match & same_text(i, new_lo, top)
        later = reachable[max(0, new_lo - lo): top + 2 - lo]
        row = _warp_row(match, later, max(0, lo - new_lo))
        if not row.any():
            return lag
        cols = np.flatnonzero(row)
        lo, hi = new_lo + int(cols[0]), new_lo + int(cols[-1])
        reachable = row[cols[0]: cols[-1] + 1]
    return None if lo == 0 else ta + 1


DTW_SLACK_STEPS = 1
DTW_SLACK_FRACTION = 0.1
"""How far out of step the alignment lets the two histories run: ``k`` steps
back on one side pairs with ``k`` give or take ``1 + 0.1 k`` on the other.
Enough for the timing differences between a task's branches (Gear Bot's
two sides drift a few steps apart over the 500 since their flips at 5 Hz),
not for one side waiting on a frame while the other acts: a stretch of
nothing visible changing (Pup Go Car's drill on the screw while it
tightens, two steps at 5 Hz) is evidence of how long it lasted, which a
policy can count. With a slack of 2 steps those Pup Go Car decisions came
out as never told apart; Gear Bot's and Relay's distances are the same
with 1 or 2."""


def _warp_row(match: npt.NDArray[np.bool_], later: npt.NDArray[np.bool_],
              offset: int) -> npt.NDArray[np.bool_]:
    """One row of the backwards alignment. ``match``: this row's matches over
    its columns; ``later``: the aligned columns of the row one step later,
    from column ``offset`` of this row's on. A column is aligned when it
    matches and a run of matches leads from it rightwards (``b`` waiting while
    ``a`` moves on, read backwards) to a column whose own or right neighbour
    was aligned one row later."""
    n = len(match)
    before = np.zeros(n + 1, dtype=bool)
    before[offset: offset + len(later)] = later[: n + 1 - offset]
    seed = match & (before[:n] | before[1:])
    run = np.cumsum(match & ~np.concatenate([[False], match[:-1]]))  # run id per column
    last_seed = np.full(int(run[-1]) + 1 if n else 1, -1)
    np.maximum.at(last_seed, run[seed], np.flatnonzero(seed))
    return match & (np.arange(n) <= last_seed[run])


def _instruction_match(ia: Sequence[str], ib: Sequence[str]) -> Any:
    """``f(i, lo, hi)``: whether ``ia[i]`` equals each of ``ib[lo..hi]``."""
    codes: dict[str, int] = {}
    ca = np.array([codes.setdefault(x, len(codes)) for x in ia])
    cb = np.array([codes.setdefault(x, len(codes)) for x in ib])
    return lambda i, lo, hi: cb[lo: hi + 1] == ca[i]

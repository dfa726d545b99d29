"""``ltbench probe``: aliased-decision accuracy, the memory signal at any scale (DESIGN 7).

Closed-loop scores mix motor skill and memory. The probe measures memory
alone: at each aliased decision point of held-out expert episodes the policy
is fed the expert's own history (teacher forcing) and its action chunk is
scored against the expert's choice and the aliased alternative.

Episodes. Noise-free expert episodes on evaluation seeds (``--seed``, from
:data:`ltbench.data.collect.EVAL_SEED_START`, which collection never uses), recorded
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

Scoring. One teacher-forced pass per episode gives the policy's chunk at
every timestep: the episode's observations are fed step by step through
``act_chunk`` (the whole chunk that ``act`` takes its first action from:
the same path as a rollout), or ``act`` for a policy without one (its chunk
is that one action). The chunk is clipped to [-1, 1] and fitted to the
audit's chunk length (``chunk_steps``: 0.5 s, at least 2 steps): cut when
longer, the last action repeated when shorter. The decision is *correct*
when :func:`~ltbench.evaluation.aliasing.chunk_difference` (the mean over the chunk's
steps of the L2 distance of the translation parts, both arms: the audit's
own measure) to the expert's chunk is strictly smaller than to the
alternative's; an exact tie counts as wrong. The two references are more
than the audit threshold (0.25) apart by construction.

Chance is 0.5: every decision is two-way, and the two sides of a pair see
the same observation, so a policy whose chunk does not depend on the past
outputs the same chunk on both and gets exactly one of the two right,
whatever that chunk is (up to its sampling noise and the audit's 5 mm
tolerance): memoryless policies sit at chance by construction, whatever
their motor skill. A uniformly random policy is at 0.5 in expectation by the
same symmetry. Where more than two branches alias (Circuit's one-shot
start, one branch per target), the matching pairs them up two by two. The
*expert* reference is 1.0 by construction (its chunk is the expert's chunk,
at distance 0): ``--policy expert`` scores the recorded expert chunks (with
``--closed-loop`` the scripted expert drives). Accuracy carries a 95% Wilson
interval (:func:`ltbench.core.stats.proportion_interval`), which treats the
decisions as independent; the two sides of a pair and the neighbouring
decisions of one episode are not quite, so read its width as a lower bound.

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
distance (``never``). Accuracy is binned by this distance in
powers of two (1, 2-3, 4-7, 8-15, ...), which line up with the context
lengths sweeps use (``by_distance``; ``by_exact_distance`` counts each
distance, and the plot shows each one where a panel has at most
:data:`ltbench.reporting.probe_plots.EXACT_DISTANCES`). The last change of
``hidden`` would be the natural
*event*, but it does not say what a policy can see: in Relay the last
change before both aliased decisions is a tap on pad A, the same-looking
event on both branches.

Closed loop (``--closed-loop``). For each episode and each stage holding one
of its decisions, the expert prefix (``options={"prefix": "expert",
"until_stage": k}``, DESIGN 3.4) drives the same seed to the start of stage
``k``; the policy is fed the prefix's observations (its memory holds the
expert's history) and then drives. The trial is *right* when the next stage
is reached without a broken rule, *wrong* when a rule breaks (Relay: the
wrong pad or the button out of turn), and a *timeout* after twice the
expert's steps in that stage (at least 5 s) or at the episode's end.
``ltbench eval --expert-prefix`` plays the same takeovers as scored
episodes (:func:`takeover_plan`, :func:`ltbench.evaluation.vector.run_prefix_episodes`).

Results CSV (``--csv``): one row per decision (``probe = teacher_forced``)
and one per closed-loop trial (``probe = closed_loop``), columns
:data:`PROBE_COLUMNS`, keyed like the episode results by task, mode,
configuration, policy, context length and training seed (plus checkpoint,
control rate, probe kind, evaluation seed and timestep,
:data:`PROBE_KEY_COLUMNS`); rows already there are skipped, and the rows of
one run are appended in one atomic write (``O_APPEND`` under ``flock``, as
:mod:`ltbench.core.results`). One row per decision keeps everything needed to
regroup (by distance, stage, training seed) without rerunning.
:func:`ltbench.reporting.probe_plots.plot_probe` draws accuracy against
context length per policy, with chance and the expert as reference lines,
and the distance-binned view; ``ltbench probe-plot`` does it from CSVs.
"""

from __future__ import annotations

import os
import time
from collections import defaultdict
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import Policy, batch_obs
from ltbench.core.results import append_rows, read_rows
from ltbench.core.stats import proportion_interval
from ltbench.core.types import CAMERAS, OBS_MODES

if TYPE_CHECKING:

    from ltbench.evaluation import aliasing  # imported where used: it pulls in scipy

CHANCE = 0.5
"""Chance accuracy of a two-way decision (module docstring)."""
CHUNK_SECONDS = 0.5
"""The audit's chunk length, in seconds: decisions and scores use it."""
BRANCH_SECONDS = 2.0
"""How far ahead the two sides' expert futures must still differ (by more
than the audit threshold) for a pair to be a decision between branches."""
MAX_BATCH = 32
"""Episodes teacher-forced side by side (the policy's ``num_envs``)."""
DEFAULT_CONFIGS = 4
"""Held-out configurations per seed in ``one_shot`` mode."""
CLOSED_LOOP_FACTOR = 2.0
"""A closed-loop trial may take this many times the expert's steps in its stage..."""
CLOSED_LOOP_MIN_S = 5.0
"""... and at least this many seconds."""
NEVER = "never"
"""The distance bin of decisions whose histories never differ."""
PRIVILEGED_KEYS = ("hidden", "stage")

PROBE_COLUMNS = (
    "task", "mode", "config", "split", "policy", "context_length", "train_seed", "checkpoint",
    "control_hz", "obs_mode", "probe", "eval_seed", "timestep", "stage", "alt_config",
    "alt_seed", "alt_timestep", "alt_stage", "distance", "correct", "outcome",
    "dist_expert", "dist_alternative", "action_difference", "position_deviation_m",
    "chunk_steps", "ltbench_version", "code_revision", "mujoco_version", "hostname",
)
"""The probe CSV: one row per decision or closed-loop trial."""
PROBE_KEY_COLUMNS = (
    "task", "mode", "config", "policy", "context_length", "train_seed", "checkpoint",
    "control_hz", "probe", "eval_seed", "timestep", "stage",
)
"""The columns that identify a row: a rerun skips rows whose key exists."""

PolicyBuilder = Callable[[Any, int], Policy]
"""``build(env, num_envs) -> policy``: the env is the probe's, in the policy's
observation mode (a learned policy without checkpoint takes its shapes from
it; the expert drives it in closed loop)."""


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


def distance_bin(distance: int | None) -> tuple[int, str]:
    """``(order, label)`` of a distance's power-of-two bin: 1, 2-3, 4-7, ..."""
    if distance is None:
        return 1 << 62, NEVER
    lo = 1 << (max(1, int(distance)).bit_length() - 1)
    hi = 2 * lo - 1
    return lo, str(lo) if lo == hi else f"{lo}-{hi}"


# ------------------------------------------------------------ teacher forcing
def check_obs_mode(obs_mode: str) -> None:
    if obs_mode not in OBS_MODES:
        raise ConfigError(f"obs_mode must be one of {', '.join(OBS_MODES)}, got {obs_mode!r}")


def policy_keys(obs_keys: Iterable[str], obs_mode: str) -> list[str]:
    """The recorded keys a policy in ``obs_mode`` sees (``instruction`` aside)."""
    check_obs_mode(obs_mode)
    keys = [k for k in obs_keys if k != "instruction"]
    if obs_mode != "privileged":
        keys = [k for k in keys if k not in PRIVILEGED_KEYS]
    if obs_mode == "rgb":
        keys = [k for k in keys if k != "objects"]
    if "rgb" not in obs_mode:
        keys = [k for k in keys if not k.startswith("rgb_")]
    return sorted(keys)


def teacher_forced_chunks(policy: Policy, episodes: Sequence[ProbeEpisode], obs_mode: str,
                          steps: Sequence[int] | None = None) -> list[np.ndarray]:
    """:func:`ltbench.core.policy.teacher_forced_chunks` along probe episodes: the
    keys :func:`policy_keys` gives for ``obs_mode``, each env reset with its
    episode's seed."""
    from ltbench.core.policy import teacher_forced_chunks as forced

    keys = policy_keys(episodes[0].obs, obs_mode) if episodes else []
    return forced(policy, [{k: e.obs[k] for k in keys} for e in episodes],
                  [e.trajectory.instructions for e in episodes],
                  seeds=[e.seed for e in episodes], steps=steps)


def expert_chunks(probe_set: ProbeSet) -> list[np.ndarray]:
    """The expert's own chunks, ``(T, chunk_steps, 16)``: the 1.0 reference."""
    return [e.trajectory.chunks() for e in probe_set.episodes]


def fit_chunk(chunk: np.ndarray, steps: int) -> np.ndarray:
    """``(H, 16)`` cut to ``steps``, or padded by repeating its last action."""
    if len(chunk) >= steps:
        return chunk[:steps]
    return np.concatenate([chunk, np.repeat(chunk[-1:], steps - len(chunk), axis=0)])


@dataclass(frozen=True)
class DecisionScore:
    decision: Decision
    dist_expert: float
    dist_alternative: float

    @property
    def correct(self) -> bool:
        return self.dist_expert < self.dist_alternative


def score_decisions(probe_set: ProbeSet, chunks: Sequence[np.ndarray]) -> list[DecisionScore]:
    """Score each decision from the chunks of :func:`teacher_forced_chunks`."""
    from ltbench.evaluation import aliasing

    if len(chunks) != len(probe_set.episodes):
        raise ConfigError(f"{len(chunks)} chunk arrays for {len(probe_set.episodes)} episodes")
    steps = probe_set.chunk_steps
    references = [e.trajectory.chunks() for e in probe_set.episodes]
    scores = []
    for d in probe_set.decisions:
        pred = fit_chunk(np.clip(chunks[d.episode][d.timestep], -1.0, 1.0), steps)
        own, alt = references[d.episode][d.timestep], references[d.alt_episode][d.alt_timestep]
        scores.append(DecisionScore(d, float(aliasing.chunk_difference(pred, own)),
                                    float(aliasing.chunk_difference(pred, alt))))
    return scores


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
    ``seeds`` (recorded in ``workers`` processes, :func:`collect_episodes`):
    under ``configs`` (one per seed) when given, else under the
    configurations the probe draws from ``split`` (:func:`probe_runs`)."""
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


# ------------------------------------------------------------------- summary
def _rate(k: int, n: int) -> dict[str, Any]:
    iv = proportion_interval(k, n) if n else None
    return {"accuracy": None if iv is None else iv.mean,
            "accuracy_low": None if iv is None else iv.low,
            "accuracy_high": None if iv is None else iv.high}


def summarize(probe_set: ProbeSet, scores: Sequence[DecisionScore],
              trials: Sequence[ClosedLoopTrial] | None = None) -> dict[str, Any]:
    """The probe's JSON document (without run metadata): accuracy with its
    Wilson interval, chance, decisions, by distance bin and by stage, and the
    closed-loop rates when ``trials`` is given."""
    n, k = len(scores), sum(s.correct for s in scores)
    names = probe_set.stage_names
    bins: dict[tuple[int, str], list[bool]] = defaultdict(list)
    stages: dict[str, list[bool]] = defaultdict(list)
    exact: dict[int | None, list[bool]] = defaultdict(list)
    for s in scores:
        bins[distance_bin(s.decision.distance)].append(s.correct)
        exact[s.decision.distance].append(s.correct)
        stages[names[s.decision.stage]].append(s.correct)
    doc: dict[str, Any] = {
        **_rate(k, n), "chance": CHANCE, "decisions": n, "correct": int(k),
        "by_distance": [{"bin": label, "decisions": len(v), "correct": int(sum(v)),
                         **_rate(int(sum(v)), len(v))} for (_, label), v in sorted(bins.items())],
        "by_exact_distance": [
            {"distance": d, "decisions": len(v), "correct": int(sum(v))}
            for d, v in sorted(exact.items(), key=lambda kv: (kv[0] is None, kv[0] or 0))],
        "by_stage": {name: {"decisions": len(v), "correct": int(sum(v)),
                            **_rate(int(sum(v)), len(v))} for name, v in stages.items()},
        "episodes": len(probe_set.episodes),
        "timesteps": int(sum(len(e) for e in probe_set.episodes)),
        "pairs_left_out": dict(probe_set.left_out),
        "chunk_steps": probe_set.chunk_steps,
        "distance_unit": "timesteps back to the latest observation that no time-warped "
                         "alignment of the two histories matches (disambiguation_distance)",
        "by_decision": [
            {"seed": probe_set.episodes[s.decision.episode].seed,
             "timestep": s.decision.timestep, "stage": names[s.decision.stage],
             "alt_stage": names[s.decision.alt_stage], "distance": s.decision.distance,
             "correct": bool(s.correct)} for s in scores],
        "metric": "mean over the chunk of the L2 distance of the translation parts "
                  "(aliasing.chunk_difference); correct when closer to the expert's chunk",
    }
    if trials is not None:
        doc["closed_loop"] = closed_loop_summary(trials, names)
    return doc


def closed_loop_summary(trials: Sequence[ClosedLoopTrial],
                        stage_names: Sequence[str]) -> dict[str, Any]:
    """Right-branch rate (Wilson) of closed-loop trials, and outcomes per stage."""
    right = sum(t.correct for t in trials)
    by_stage: dict[str, dict[str, int]] = defaultdict(
        lambda: {"right": 0, "wrong": 0, "timeout": 0})
    for t in trials:
        by_stage[stage_names[t.stage]][t.outcome] += 1
    rate = _rate(right, len(trials))
    return {"trials": len(trials), "right": int(right),
            "wrong": sum(t.outcome == "wrong" for t in trials),
            "timeout": sum(t.outcome == "timeout" for t in trials),
            "rate": rate["accuracy"], "rate_low": rate["accuracy_low"],
            "rate_high": rate["accuracy_high"], "by_stage": dict(by_stage)}


# ----------------------------------------------------------------------- run
@dataclass(frozen=True)
class RunInfo:
    """What identifies a probe run in its CSV rows and its document."""

    policy: str
    obs_mode: str
    context_length: int | None = None
    """``None``: read from the policy that is built."""
    train_seed: int | None = None
    checkpoint: str = ""


@dataclass(frozen=True)
class ProbeResult:
    probe_set: ProbeSet
    info: RunInfo
    scores: list[DecisionScore]
    trials: list[ClosedLoopTrial] | None
    document: dict[str, Any]

    def rows(self) -> list[dict[str, Any]]:
        """The CSV rows (:data:`PROBE_COLUMNS`): decisions, then closed-loop trials."""
        ps, info = self.probe_set, self.info
        names = ps.stage_names

        def common(ep: int) -> dict[str, Any]:
            e = ps.episodes[ep]
            return {"task": ps.task, "mode": ps.mode, "config": e.config or 0,
                    "split": "" if e.config is None else "test",
                    "policy": info.policy, "context_length": info.context_length,
                    "train_seed": "" if info.train_seed is None else info.train_seed,
                    "checkpoint": info.checkpoint, "control_hz": ps.control_hz,
                    "obs_mode": info.obs_mode, "eval_seed": e.seed,
                    "chunk_steps": ps.chunk_steps}

        rows = []
        for s in self.scores:
            d, alt = s.decision, ps.episodes[s.decision.alt_episode]
            rows.append({**common(d.episode), "probe": "teacher_forced", "timestep": d.timestep,
                         "stage": names[d.stage], "alt_config": alt.config or 0,
                         "alt_seed": alt.seed, "alt_timestep": d.alt_timestep,
                         "alt_stage": names[d.alt_stage],
                         "distance": "" if d.distance is None else d.distance,
                         "correct": s.correct, "outcome": "right" if s.correct else "wrong",
                         "dist_expert": round(s.dist_expert, 6),
                         "dist_alternative": round(s.dist_alternative, 6),
                         "action_difference": round(d.action_difference, 6),
                         "position_deviation_m": round(d.position_deviation_m, 7)})
        for t in self.trials or []:
            rows.append({**common(t.episode), "probe": "closed_loop",
                         "timestep": t.takeover_step, "stage": names[t.stage],
                         "correct": t.correct, "outcome": t.outcome})
        return rows


def probe_policy(probe_set: ProbeSet, build: PolicyBuilder, info: RunInfo, *,
                 closed: bool = False, replay_expert: bool = False,
                 env: Any = None) -> ProbeResult:
    """Teacher-force one policy at every decision (and with ``closed`` run the
    closed-loop trials).

    ``build(env, num_envs)`` makes the policy; ``env`` (in ``info.obs_mode``,
    made here when ``None`` and needed) is handed to it. ``replay_expert``
    scores the recorded expert chunks instead of a teacher-forced pass (the
    1.0 reference); ``build`` then serves the closed loop only.
    """
    import ltbench

    own_env = env is None and (closed or not replay_expert)
    if own_env:
        env = ltbench.make(probe_set.task, obs_mode=info.obs_mode,
                           control_hz=probe_set.control_hz, mode=probe_set.mode)
    try:
        t0 = time.perf_counter()
        context = info.context_length
        if replay_expert or not probe_set.decisions:  # nothing to teacher-force for
            chunks = expert_chunks(probe_set)
        else:
            needed = [0] * len(probe_set.episodes)  # up to each episode's last decision
            for d in probe_set.decisions:
                needed[d.episode] = max(needed[d.episode], d.timestep + 1)
            policy = build(env, max(1, min(MAX_BATCH, sum(n > 0 for n in needed))))
            context = context if context is not None else int(policy.context_length)
            chunks = teacher_forced_chunks(policy, probe_set.episodes, info.obs_mode, needed)
        scores = score_decisions(probe_set, chunks)
        t1 = time.perf_counter()
        trials = closed_loop(probe_set, build, obs_mode=info.obs_mode, env=env) if closed \
            else None
        t2 = time.perf_counter()
    finally:
        if own_env:
            env.close()
    doc = summarize(probe_set, scores, trials)
    doc["teacher_forced_s"] = round(t1 - t0, 3)
    if closed:
        doc["closed_loop_s"] = round(t2 - t1, 3)
    info = RunInfo(info.policy, info.obs_mode, 1 if context is None else context,
                   info.train_seed, info.checkpoint)
    return ProbeResult(probe_set, info, scores, trials, doc)


def registered_builder(name: str, checkpoint: str | None = None,
                       seed: int | None = None) -> PolicyBuilder:
    """``build(env, num_envs)`` for a registered policy (``make_policy``)."""
    from ltbench.core.policy import make_policy

    def build(env: Any, num_envs: int) -> Policy:
        kwargs: dict[str, Any] = {"seed": seed}
        if checkpoint is not None:
            kwargs["checkpoint"] = checkpoint
        if name != "expert":  # the expert takes its env's size
            kwargs["num_envs"] = num_envs
        return make_policy(name, env, **kwargs)

    return build


def run_probe(task: str, *, policy: str | None = None, checkpoint: str | None = None,
              mode: str = "language", obs_mode: str | None = None,
              control_hz: float | None = None, episodes: int = 20, seed: int | None = None,
              configs: int = DEFAULT_CONFIGS, closed: bool = False,
              train_seed: int | None = None, workers: int = 1) -> ProbeResult:
    """The whole ``ltbench probe`` run: held-out episodes, decisions, scores.

    Exactly one of ``policy`` (a registered name) and ``checkpoint`` (a
    directory; its record gives the policy, obs mode, control rate and
    context length). ``seed`` (default
    :data:`~ltbench.data.collect.EVAL_SEED_START`) is the first evaluation seed.
    """
    from ltbench.core.registry import policy_entry_points, task_id, task_spec
    from ltbench.core.seeds import EVAL_SEED_START, check_eval_seeds
    from ltbench.learning.learned import read_spec

    start = time.perf_counter()
    full_id = task_id(task)
    spec_modes = task_spec(full_id).modes
    if mode not in spec_modes:
        raise UnknownNameError("mode", mode, spec_modes, where=full_id)
    if (policy is None) == (checkpoint is None):
        raise ConfigError("give exactly one of --checkpoint DIR and --policy NAME")
    if episodes < 1:
        raise ConfigError(f"episodes must be >= 1, got {episodes}")
    seed = EVAL_SEED_START if seed is None else int(seed)
    check_eval_seeds(seed, episodes)
    context_length: int | None = None
    if checkpoint is not None:
        spec = read_spec(checkpoint)
        if obs_mode is not None and obs_mode != spec.obs_mode:
            raise ConfigError(f"checkpoint {checkpoint} was trained on obs_mode "
                              f"{spec.obs_mode!r}; got obs_mode {obs_mode!r}")
        name, obs_mode, context_length = spec.name, spec.obs_mode, spec.context_length
        control_hz = control_hz or spec.control_hz
    else:
        assert policy is not None
        if policy not in policy_entry_points():
            raise UnknownNameError("policy", policy, policy_entry_points())
        name, obs_mode = policy, obs_mode or "state"
    check_obs_mode(obs_mode)
    hz = float(control_hz or task_spec(full_id).default_control_hz)
    if hz <= 0:
        raise ConfigError(f"control_hz must be > 0, got {hz}")
    if checkpoint is not None:  # fail before recording long expert episodes
        import ltbench
        from ltbench.learning.learned import check_fits

        env = ltbench.make(full_id, obs_mode=obs_mode, control_hz=hz, mode=mode)
        try:
            check_fits(spec, env, checkpoint)
        finally:
            env.close()
    probe_set = ProbeSet.collect(full_id, range(seed, seed + episodes), control_hz=hz,
                                 mode=mode, configs=configs, images="rgb" in obs_mode,
                                 workers=workers)
    collected = time.perf_counter()
    result = probe_policy(probe_set, registered_builder(name, checkpoint, seed),
                          RunInfo(name, obs_mode, context_length, train_seed, checkpoint or ""),
                          closed=closed, replay_expert=name == "expert")
    doc = {"task": full_id, "mode": mode, "policy": name, "checkpoint": checkpoint,
           "context_length": result.info.context_length, "train_seed": train_seed,
           "obs_mode": obs_mode, "control_hz": hz, "seeds": [seed, seed + episodes - 1],
           "configs": sorted({e.config for e in probe_set.episodes if e.config is not None}),
           **result.document, "collect_s": round(collected - start, 3),
           "wall_s": round(time.perf_counter() - start, 3)}
    if name == "expert":
        doc["note"] = "teacher-forced chunks are the expert's own: 1.0 by construction"
    return ProbeResult(probe_set, result.info, result.scores, result.trials, doc)


# ----------------------------------------------------------------------- CSV
def read_probe_rows(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """Every complete row of a probe CSV (a torn last line is skipped)."""
    p = Path(path)
    if p.exists() and p.stat().st_size:
        with p.open() as f:
            header = f.readline().rstrip("\n")
        if header != ",".join(PROBE_COLUMNS):
            raise ConfigError(f"{p} is not a probe CSV (its header is not "
                              "ltbench.evaluation.probe's PROBE_COLUMNS)")
    return read_rows(p, PROBE_COLUMNS)


def append_probe_rows(path: str | os.PathLike[str], rows: Iterable[Mapping[str, Any]]) -> int:
    """Append the rows whose key is not there yet, in one atomic write (header
    first if the file is new); returns how many were written."""
    rows = list(rows)
    unknown = {c for r in rows for c in r} - set(PROBE_COLUMNS)
    if unknown:
        raise ConfigError(f"unknown probe columns {sorted(unknown)}")
    return append_rows(path, rows, PROBE_COLUMNS, key_columns=PROBE_KEY_COLUMNS)

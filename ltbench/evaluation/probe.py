"""``ltbench probe``: aliased-decision accuracy, the memory signal at any scale (DESIGN 7).

Closed-loop scores mix motor skill and memory. The probe measures memory
alone: at each aliased decision point of held-out expert episodes the policy
is fed the expert's own history (teacher forcing) and its action chunk is
scored against the expert's choice and the aliased alternative. The
held-out episodes and their decisions come from
:mod:`ltbench.evaluation.decisions`; ``--closed-loop`` adds the expert-prefix
trials of :mod:`ltbench.evaluation.takeover`.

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

By distance. Each decision carries its disambiguation distance
(:func:`ltbench.evaluation.decisions.disambiguation_distance`), and accuracy
is binned by it in powers of two (1, 2-3, 4-7, 8-15, ...), which line up
with the context lengths sweeps use (``by_distance``; ``by_exact_distance``
counts each distance, and the plot shows each one where a panel has at most
:data:`ltbench.reporting.probe_plots.EXACT_DISTANCES`).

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
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import Policy
from ltbench.core.results import append_rows, read_rows
from ltbench.core.stats import proportion_interval
from ltbench.core.types import OBS_MODES
from ltbench.evaluation.decisions import DEFAULT_CONFIGS, Decision, ProbeEpisode, ProbeSet
from ltbench.evaluation.takeover import ClosedLoopTrial, PolicyBuilder, closed_loop

CHANCE = 0.5
"""Chance accuracy of a two-way decision (module docstring)."""
MAX_BATCH = 32
"""Episodes teacher-forced side by side (the policy's ``num_envs``)."""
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
    :data:`~ltbench.core.seeds.EVAL_SEED_START`) is the first evaluation seed.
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

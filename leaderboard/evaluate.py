"""``ltbench submit``: evaluate a validated submission and write its board entry.

An evaluation (:class:`EvalPlan`) runs, for every registered task (so a
task added to the registry joins by itself): ``episodes`` closed-loop
episodes on evaluation seeds ``seed, seed + 1, ...`` (which collection never
uses), each on a configuration of the ``test`` split (Circuit's held-out
configurations, spread evenly); the memory probe (:mod:`ltbench.evaluation.probe`) on
``probe_episodes`` held-out expert episodes; and the per-step latency at
the context positions ``latency_positions``, on the first task the policy
can be built for. The policy runs in the sandbox
(:mod:`ltbench.leaderboard.sandbox`) the whole time.

A failure (exception, crash, hang, bad action, memory) ends its episode with
score 0, is recorded with its kind and message, and a fresh sandbox starts
for the next episode; a policy that cannot be built is recorded as that for
every episode of the task. Nothing a policy does stops the evaluation.

An entry is a folder ``BOARD/<id>/`` holding ``entry.json`` (the record),
``episodes.csv`` (one row per episode: :data:`ltbench.core.results.COLUMNS` plus
``outcome`` and ``message``) and ``probe.csv`` (one row per probe decision).
It is written into a temporary folder and renamed into place, so an entry is
either whole or absent, and each entry has its own folder: evaluating one
submission never touches another's entry. Only the plan with the default
settings, on the test split and on secret seeds (``--seed-secret FILE``, the
board operator's, never in the repository nor visible in the sandbox), is
*official*: on public seeds a submission that imports ltbench can rebuild an
episode in a simulator of its own and replay the expert there. A secret-seed
entry names each episode by its index, never its seed.
"""

from __future__ import annotations

import functools
import hashlib
import hmac
import json
import re
import shutil
import statistics
import sys
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs
from ltbench.core.results import COLUMNS, append_rows, provenance
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.core.stats import bootstrap_interval, proportion_interval
from ltbench.core.types import EpisodeResult
from ltbench.evaluation.rollout import Rollout, episode_row
from ltbench.leaderboard.sandbox import PolicyFailure, SandboxedPolicy, SandboxLimits
from ltbench.leaderboard.submission import Submission, stage

OFFICIAL_LATENCY_POSITIONS = (16, 1024, 8192)
MIN_SECRET_BYTES = 16
SECRET_SEED_RANGE = 2**31
"""Secret seeds lie in ``EVAL_SEED_START + [0, SECRET_SEED_RANGE)``."""
LATENCY_WINDOW = 5
"""Latency at position ``p`` is the median of the steps ``p - 4 .. p``."""
ENTRY_COLUMNS = (*COLUMNS, "outcome", "message")
ENTRY_FILE = "entry.json"
EPISODES_FILE = "episodes.csv"
PROBE_FILE = "probe.csv"
SCHEMA_VERSION = 1
BUILD_FAILED = "could not build the policy"
"""How the message of an episode whose policy could not be built begins."""
MESSAGES_KEPT = 5
"""Failure messages kept per task in ``entry.json`` (all are in the CSV)."""


@dataclass(frozen=True)
class EvalPlan:
    """What one evaluation runs; the defaults are the official plan."""

    tasks: tuple[str, ...] | None = None
    """Task ids; ``None``: every registered task."""
    episodes: int = 20
    seed: int = EVAL_SEED_START
    split: str = "test"
    probe_episodes: int = 20
    """Held-out expert episodes for the probe (0: no probe)."""
    latency_positions: tuple[int, ...] = OFFICIAL_LATENCY_POSITIONS
    limits: SandboxLimits = field(default_factory=SandboxLimits)
    seed_secret: bytes | None = field(default=None, repr=False)
    """The board operator's secret (``--seed-secret FILE``): the episodes' and
    the probe's seeds are drawn from it (:meth:`seeds`), never the public
    ``seed, seed + 1, ...`` a submission could replay; only then is the plan
    official. Never written to an entry."""

    def __post_init__(self) -> None:
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.probe_episodes < 0:
            raise ConfigError(f"probe_episodes must be >= 0, got {self.probe_episodes}")
        if self.split not in ("train", "test"):
            raise ConfigError(f"split must be 'train' or 'test', got {self.split!r}")
        if not self.latency_positions or min(self.latency_positions) < 1:
            raise ConfigError(f"latency positions must be >= 1, got {self.latency_positions}")
        if self.seed < EVAL_SEED_START:
            raise ConfigError(f"evaluation seeds start at {EVAL_SEED_START} (below are "
                              f"collection seeds), got {self.seed}")
        if self.seed_secret is not None and len(self.seed_secret) < MIN_SECRET_BYTES:
            raise ConfigError(f"the seed secret must hold at least {MIN_SECRET_BYTES} bytes, "
                              f"got {len(self.seed_secret)}")

    def seeds(self, task: str, count: int, purpose: str = "episode") -> list[int]:
        """The evaluation seeds of ``task``'s ``count`` episodes (``purpose``:
        ``episode`` or ``probe``): public, ``seed, seed + 1, ...``; with a
        secret, each an HMAC-SHA256 of the secret and the episode, from
        :data:`EVAL_SEED_START` up (never a collection seed)."""
        if self.seed_secret is None:
            return [self.seed + i for i in range(count)]
        return [EVAL_SEED_START + int.from_bytes(hmac.new(
            self.seed_secret, f"{purpose}:{task}:{i}".encode(), hashlib.sha256).digest()[:4],
            "little") % SECRET_SEED_RANGE for i in range(count)]

    def task_ids(self) -> list[str]:
        from ltbench.core.registry import task_id, task_specs

        return sorted(task_specs()) if self.tasks is None else [task_id(t) for t in self.tasks]

    @property
    def official(self) -> bool:
        """The default plan on the test split, on secret seeds: the only one
        whose entries rank."""
        default = EvalPlan()
        return (self.tasks is None and self.split == "test" and self.seed_secret is not None
                and (self.episodes, self.seed, self.probe_episodes, self.latency_positions)
                == (default.episodes, default.seed, default.probe_episodes,
                    default.latency_positions))

    def describe(self) -> dict[str, Any]:
        return {"official": self.official, "split": self.split, "tasks": self.task_ids(),
                "episodes": self.episodes,
                "seeds": ("secret" if self.seed_secret is not None
                          else [self.seed, self.seed + self.episodes - 1]),
                "probe_episodes": self.probe_episodes,
                "latency_positions": list(self.latency_positions),
                "limits": {k: v for k, v in asdict(self.limits).items() if k != "hidden"}}


def split_configs(task: str, split: str, episodes: int) -> list[int | None]:
    """One configuration per episode, spread evenly over ``split``'s (``None``
    for a task with a single configuration)."""
    from ltbench.core.registry import load_attr, task_spec

    env_cls = load_attr(task_spec(task).entry_point)
    if not hasattr(env_cls, "config_ids"):
        return [None] * episodes
    ids = tuple(env_cls.config_ids(split))
    return [int(ids[(i * len(ids)) // episodes]) for i in range(episodes)]


def entry_id(submission: Submission) -> str:
    """A file-safe id: the name's letters and digits, then the content hash."""
    slug = re.sub(r"[^a-z0-9]+", "-", submission.name.lower()).strip("-")[:40] or "entry"
    return f"{slug}-{submission.sha256[:10]}"


# ---------------------------------------------------------------- episodes
PolicyStarter = Callable[[Any, int], Any]
"""``start(env, num_envs)``: a fresh policy for an env's task."""
Starter = Callable[[Submission, str, int, SandboxLimits, list[Any]], PolicyStarter]
"""``starter(staged, task, seed, limits, started)``: the ``start`` of one task's
policies, each appended to ``started`` (closed by the caller)."""


def sandbox_starter(staged: Submission, task: str, seed: int, limits: SandboxLimits,
                    started: list[Any]) -> PolicyStarter:
    """A submission's policies, each in a fresh sandbox."""
    def start(env: Any, num_envs: int) -> SandboxedPolicy:
        base = env.unwrapped
        policy = SandboxedPolicy(
            staged.folder, staged.entry_point, staged.weights, task=task,
            observation_space=base.observation_space, num_envs=num_envs, seed=seed,
            control_hz=float(getattr(base, "control_hz", staged.control_hz)),
            obs_mode=staged.obs_mode, limits=limits)
        started.append(policy)
        return policy

    return start


def _close(policies: list[Any]) -> None:
    for p in policies:
        close = getattr(p, "close", None)
        if close is not None:
            close()


def _episode(env: Any, policy: Any, seed: int, config: int | None,
             ) -> EpisodeResult:
    """One closed-loop episode; a :class:`PolicyFailure` is returned as a failed result."""
    start = time.perf_counter()
    run, outcome, message = Rollout(), "ok", ""
    try:
        run.play(env, policy, seed, None if config is None else {"config": config})
    except PolicyFailure as failure:
        outcome, message = failure.kind, f"step {run.steps}: {failure}"
    base, info = env.unwrapped, run.info
    mean_ms, p95_ms = run.latency_ms()
    ok = outcome == "ok"
    return EpisodeResult(
        task=base.task_id, config=int(getattr(base, "config", 0) or 0), seed=seed,
        score=float(info["score"]) if ok else 0.0, success=ok and bool(info["success"]),
        stages=list(info.get("stages", [])), fired=[], recovered=[], steps=run.steps,
        sha256=run.hash.hexdigest(), split=str(getattr(base, "split", "test")),
        wall_s=time.perf_counter() - start, latency_ms_mean=mean_ms, latency_ms_p95=p95_ms,
        extra={"outcome": outcome, "message": message})


def _failed(task: str, seed: int, config: int | None, split: str,
            failure: PolicyFailure) -> EpisodeResult:
    return EpisodeResult(task=task, config=config or 0, seed=seed, score=0.0, success=False,
                         stages=[], fired=[], recovered=[], steps=0, sha256="", split=split,
                         extra={"outcome": failure.kind,
                                "message": f"{BUILD_FAILED}: {failure}"})


def run_task(staged: Submission, task: str, plan: EvalPlan, log: Callable[[str], None],
             starter: Starter = sandbox_starter) -> list[EpisodeResult]:
    """Every episode of one task; failures recorded, never raised."""
    import ltbench

    env = ltbench.make(task, obs_mode=staged.obs_mode, control_hz=staged.control_hz)
    started: list[Any] = []
    start = starter(staged, task, plan.seed, plan.limits, started)
    results: list[EpisodeResult] = []
    policy: Any = None
    build_failure: PolicyFailure | None = None
    try:
        seeds = plan.seeds(task, plan.episodes)
        for i, config in enumerate(split_configs(task, plan.split, plan.episodes)):
            seed = seeds[i]
            if policy is None and build_failure is None:
                try:
                    policy = start(env, 1)
                except PolicyFailure as failure:
                    build_failure = failure  # deterministic: not retried for this task
            if build_failure is not None:
                results.append(_failed(task, seed, config, plan.split, build_failure))
                continue
            assert policy is not None
            r = _episode(env, policy, seed, config)
            if r.extra["outcome"] != "ok":
                _close([policy])
                policy = None
            log(f"  {task} {_which(plan, i, seed)}: score {r.score:.3f} {r.extra['outcome']}"
                + (f" ({r.extra['message']})" if r.extra["message"] else ""))
            results.append(r)
    finally:
        _close(started)
        env.close()
    for i, r in enumerate(results):
        r.extra["where"] = _which(plan, i, r.seed)
        if plan.seed_secret is not None:  # an entry never shows a secret seed: its index
            r.seed = i
    return results


def _which(plan: EvalPlan, index: int, seed: int) -> str:
    return f"episode {index}" if plan.seed_secret is not None else f"seed {seed}"


def task_summary(results: Sequence[EpisodeResult]) -> dict[str, Any]:
    scores = bootstrap_interval([r.score for r in results])
    k, n = sum(r.success for r in results), len(results)
    rate = proportion_interval(k, n)
    failures = Counter(r.extra["outcome"] for r in results if r.extra["outcome"] != "ok")
    return {
        "episodes": n, "score": {"mean": scores.mean, "low": scores.low, "high": scores.high},
        "successes": k, "success_rate": {"mean": rate.mean, "low": rate.low, "high": rate.high},
        "failures": dict(failures),
        "messages": [f"{r.extra.get('where', f'seed {r.seed}')}: {r.extra['outcome']}: "
                     f"{r.extra['message']}"
                     for r in results if r.extra["outcome"] != "ok"][:MESSAGES_KEPT],
        "configs": sorted({r.config for r in results}),
        "splits": sorted({r.split for r in results}),
    }


# ------------------------------------------------------------ probe, latency
def run_probe(staged: Submission, task: str, plan: EvalPlan, ident: str,
              starter: Starter = sandbox_starter) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """The memory probe's summary and its rows; a failure is the summary's ``error``."""
    from ltbench.evaluation.probe import RunInfo, probe_policy

    seeds = tuple(plan.seeds(task, plan.probe_episodes, "probe"))
    probe_set = _probe_set(task, seeds, staged.control_hz, "rgb" in staged.obs_mode)
    started: list[Any] = []
    start = starter(staged, task, plan.seed, plan.limits, started)
    try:
        result = probe_policy(probe_set, start, RunInfo(ident, staged.obs_mode,
                                                        staged.context_length),
                              replay_expert=getattr(starter, "replays_expert", False))
    except PolicyFailure as failure:
        return {"error": failure.kind, "message": str(failure)}, []
    finally:
        _close(started)
    doc = result.document
    rows = result.rows()
    if plan.seed_secret is not None:  # the rows name each episode by its index, not its seed
        index = {seed: i for i, seed in enumerate(seeds)}
        rows = [{**r, "eval_seed": index[int(r["eval_seed"])]} for r in rows]
    keep = ("accuracy", "accuracy_low", "accuracy_high", "chance", "decisions", "correct")
    return ({k: doc[k] for k in keep} | {"configs": sorted({e.config for e in probe_set.episodes
                                                            if e.config is not None})},
            rows)


@functools.lru_cache(maxsize=8)
def _probe_set(task: str, seeds: tuple[int, ...], control_hz: float, images: bool) -> Any:
    """The probe's held-out expert episodes, recorded once for every submission
    evaluated in this process at the same settings (a ``ProbeSet`` is immutable)."""
    from ltbench.evaluation.decisions import ProbeSet

    return ProbeSet.collect(task, seeds, control_hz=control_hz, images=images)


def measure_latency(staged: Submission, task: str, plan: EvalPlan,
                    starter: Starter = sandbox_starter) -> dict[str, Any]:
    """Milliseconds per ``act`` (across the pipe) at each context position: the
    policy drives the task without a reset of its memory for ``max(positions)``
    steps (the env restarts on new seeds when an episode ends)."""
    import ltbench

    env = ltbench.make(task, obs_mode=staged.obs_mode, control_hz=staged.control_hz)
    started: list[Any] = []
    try:
        policy = starter(staged, task, plan.seed, plan.limits, started)(env, 1)
        policy.episode_limit = None  # thousands of steps: only the per-step limit applies
        seed = plan.seed
        obs, _ = env.reset(seed=seed)
        policy.reset(seeds=[seed])
        times: list[float] = []
        for _ in range(max(plan.latency_positions)):
            t0 = time.perf_counter()
            action = policy.act(batch_obs(obs))[0]
            times.append(time.perf_counter() - t0)
            obs, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                seed += 1
                obs, _ = env.reset(seed=seed)
    except PolicyFailure as failure:
        return {"error": failure.kind, "message": str(failure)}
    finally:
        _close(started)
        env.close()
    return {str(p): 1e3 * statistics.median(times[max(0, p - LATENCY_WINDOW):p])
            for p in plan.latency_positions}


# -------------------------------------------------------------------- entry
def evaluate(submission: Submission, plan: EvalPlan, board: str | Path,
             log: Callable[[str], None] | None = None, starter: Starter | None = None,
             ) -> Path:
    """Evaluate ``submission`` under ``plan`` and write its entry under ``board``.

    Its policies run each in a sandbox, from a staged copy of its folder;
    ``starter`` replaces that for ltbench's own reference policies
    (:mod:`ltbench.leaderboard.references`), which run in this process."""
    say = log or (lambda text: print(text, file=sys.stderr, flush=True))
    started = time.perf_counter()
    board = Path(board)
    board.mkdir(parents=True, exist_ok=True)
    ident = entry_id(submission)
    work = Path(tempfile.mkdtemp(prefix=f".{ident}-", dir=board))
    try:
        if starter is not None:
            doc = _evaluate_staged(submission, plan, ident, work, say, starter)
        else:
            staged = stage(submission, Path(tempfile.mkdtemp(prefix="ltbench-submission-")))
            try:
                doc = _evaluate_staged(staged, plan, ident, work, say)
            finally:
                shutil.rmtree(staged.folder, ignore_errors=True)
        doc["wall_s"] = round(time.perf_counter() - started, 2)
        doc["submission_sha256"] = submission.sha256
        doc["reference"] = starter is not None
        (work / ENTRY_FILE).write_text(json.dumps(doc, indent=1, sort_keys=True))
        return _publish(work, board / ident)
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _evaluate_staged(staged: Submission, plan: EvalPlan, ident: str, work: Path,
                     say: Callable[[str], None], starter: Starter = sandbox_starter,
                     ) -> dict[str, Any]:
    from ltbench.evaluation.probe import append_probe_rows

    tasks = plan.task_ids()
    per_task: dict[str, Any] = {}
    probes: dict[str, Any] = {}
    built: list[str] = []  # the tasks the policy could be built for
    for task in tasks:
        say(f"{staged.name}: {task}, {plan.episodes} episodes on the {plan.split} split")
        results = run_task(staged, task, plan, say, starter)
        rows = [episode_row(r, context_length=staged.context_length) | {
            "policy": ident, "outcome": r.extra["outcome"], "message": r.extra["message"]}
            for r in results]
        append_rows(work / EPISODES_FILE, rows, columns=ENTRY_COLUMNS)
        per_task[task] = task_summary(results)
        unbuildable = [r for r in results if r.extra["message"].startswith(BUILD_FAILED)]
        if len(unbuildable) < len(results):
            built.append(task)
        if not plan.probe_episodes:
            continue
        if unbuildable and task not in built:  # no need to record expert episodes for it
            first = unbuildable[0].extra
            probes[task] = {"error": first["outcome"], "message": first["message"]}
            continue
        say(f"{staged.name}: {task}, memory probe on {plan.probe_episodes} episodes")
        probes[task], probe_rows = run_probe(staged, task, plan, ident, starter)
        if probe_rows:
            append_probe_rows(work / PROBE_FILE, probe_rows)
    latency_task = (built or tasks)[0]
    say(f"{staged.name}: latency on {latency_task} at context positions "
        f"{list(plan.latency_positions)}")
    latency = measure_latency(staged, latency_task, plan, starter)
    prov = provenance()
    return {
        "schema": SCHEMA_VERSION, "id": ident, "name": staged.name,
        "authors": list(staged.authors), "contact": staged.contact, "license": staged.license,
        "compute": staged.compute, "entry_point": staged.entry_point,
        "context_length": staged.context_length, "control_hz": staged.control_hz,
        "obs_mode": staged.obs_mode, "parameter_count": staged.weight_parameters,
        "evaluated_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "code_revision": prov["code_revision"], "ltbench_version": prov["ltbench_version"],
        "mujoco_version": prov["mujoco_version"], "evaluation": plan.describe(),
        "tasks": per_task, "probe": probes,
        "latency_ms": {"task": latency_task, **latency},
        "failures": sum(sum(t["failures"].values()) for t in per_task.values()),
        "mean_score": float(np.mean([t["score"]["mean"] for t in per_task.values()])),
        "files": {"episodes": EPISODES_FILE,
                  **({"probe": PROBE_FILE} if (work / PROBE_FILE).exists() else {})},
    }


def _publish(work: Path, final: Path) -> Path:
    """Move the finished entry into place; a previous entry of the same id is replaced."""
    old = None
    if final.exists():
        old = final.with_name(f".{final.name}-old-{time.monotonic_ns()}")
        final.rename(old)
    work.rename(final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)
    return final

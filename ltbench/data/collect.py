"""Datasets: expert demonstrations, demonstration-video episodes and DAgger rollouts (DESIGN 4).

``ltbench collect`` writes one Minari dataset (HDF5 backend) per task and
kind under ``--out``, which is a Minari datasets root: with
``MINARI_DATASETS_PATH=OUT``, ``minari.load_dataset(dataset_id)`` loads it.
Dataset ids read ``ltbench/<task>/<kind>-<split>-v0``, e.g.
``ltbench/Relay-v0/expert-train-v0`` or ``ltbench/Relay-v0/dagger-expert-train-v0``
(a non-default ``mode`` or ``obs_mode`` joins the kind: ``expert-rgb-train``).

Kinds:

- ``expert``: the scripted expert drives (``noise`` adds Gaussian action
  noise from the policy's seeded stream, as in ``verify``).
- ``video`` (``--human-video``): the demonstration phase of a task's
  ``one_shot`` mode (observation key ``phase == 1``: the scripted hand
  assembles while the robot is parked). Observations only: the stored
  actions are zeros and the loader masks their loss. Collection stops at
  the first robot-phase observation, which is not stored.
- ``dagger`` (``--dagger POLICY``): the policy drives and the expert takes
  over by :class:`~ltbench.data.dagger.InterventionRule`; each step
  records whether its action was the robot's or the correction.

Per episode (Minari's layout): ``observations`` has one more entry than
``actions`` (the final observation); ``infos`` is aligned with the
observations (entry 0 is the reset's) and holds ``stage`` (int), ``phase``
(int), ``score`` (float) and ``is_correction`` (bool: whether ``actions[t]``
came from the expert intervening; ``False`` outside DAgger and at the final
observation). DAgger datasets, and expert datasets collected with action
noise, add ``expert_action`` (the noise-free expert's action at every
observation, zeros at the final one): the training targets of noisy
demonstrations, which visit off-course states and are labelled with the
way back. Episode metadata
(``dataset.storage.get_episode_metadata``) holds ``config``, ``seed``,
``kind``, ``policy``, ``score``, ``success``, ``steps``, ``stages`` (JSON),
``corrections``, ``interventions`` and ``sha256`` (of the episode's arrays).
Dataset metadata key ``ltbench`` holds the env id and kwargs, split, seed
range, collection settings, intervention rule, correction fractions, the
content hash, and :func:`ltbench.core.results.provenance` (ltbench version, code
revision, mujoco version, renderer; not the host's name).

Seeds: episode ``i`` of a collection with seed ``S`` uses seed ``S + i`` for
the environment and the policy alike. Collection seeds lie in
``[COLLECTION_SEED_START, COLLECTION_SEED_STOP)`` = ``[0, 1_000_000)``;
evaluation seeds start at ``EVAL_SEED_START`` = 1_000_000, so a policy is
never scored on a layout it was trained on.

Configurations (tasks with more than one): when the env has
``split_configs(split) -> ids``, episode ``i`` takes the ``i``-th id modulo
their number (every configuration of the split equally often); otherwise
the reset options carry ``{"split": split}`` and the task draws one from its
seeded stream. Either way the episode records the configuration the env
reports (``env.unwrapped.config``; 0 for a task without one).

Crash safety: workers write each finished episode atomically (a temporary
file, then ``os.replace``) under ``OUT/.ltbench-partial/<dataset>/``, beside
a manifest of the settings. Once every episode is there, the Minari dataset
is built in that staging folder and moved into place with one ``rename``, so
a dataset under ``OUT`` is complete by construction. A rerun after a kill
resumes when the manifest matches (episodes depend only on their seed, so
the result is identical to an uninterrupted run) and starts clean
otherwise, and says which.

Beside this module: the DAgger intervention rule (:mod:`ltbench.data.dagger`),
the episode shards (:mod:`ltbench.data.shards`), the Minari datasets on disk
(:mod:`ltbench.data.datasets`) and pooling them (:mod:`ltbench.data.merge`).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import multiprocessing
import os
import re
import shutil
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from ltbench.core.errors import ConfigError, DatasetError, UnknownNameError
from ltbench.core.processes import die_with_parent
from ltbench.core.seeds import (
    COLLECTION_SEED_START,
    COLLECTION_SEED_STOP,
    EVAL_SEED_START,
    check_collection_seeds,
)
from ltbench.core.types import ACTION_DIM, TaskSpec
from ltbench.data.dagger import Intervention, InterventionRule
from ltbench.data.datasets import (
    DATASET_VERSION,
    NAMESPACE,
    STAGING,
    dataset_path,
    dataset_provenance,
    episode_metadata,
    publish,
    read_metadata,
)
from ltbench.data.shards import (
    done_shards,
    hash_arrays,
    read_shard,
    read_shard_meta,
    shard_path,
    write_shard,
)

KINDS = ("expert", "video", "dagger")
INFO_KEYS = ("stage", "phase", "score", "is_correction")

Log = Callable[[str], None]


def check_split(spec: TaskSpec, split: str) -> None:
    """Raise unless ``split`` is one of the task's splits."""
    if split not in spec.split_sizes:
        raise UnknownNameError("split", split, spec.split_sizes, where=spec.id)


def _split_configs(env: Any, split: str) -> tuple[int, ...] | None:
    """The configuration ids of a split, if the task says (``split_configs(split)``)."""
    hook = getattr(env.unwrapped, "split_configs", None)
    return None if hook is None else tuple(int(c) for c in hook(split))


# ------------------------------------------------------------ configuration
@dataclass(frozen=True)
class CollectConfig:
    """What ``ltbench collect`` collects; checked on construction."""

    task: str
    episodes: int
    out: str
    kind: str = "expert"
    split: str = "train"
    seed: int = 0
    noise: float = 0.0
    perturb: str | None = None
    workers: int = 1
    mode: str = "language"
    obs_mode: str = "state"
    control_hz: float | None = None
    policy: str | None = None
    checkpoint: str | None = None
    rule: InterventionRule = field(default_factory=InterventionRule)

    def __post_init__(self) -> None:
        from ltbench.core.registry import task_id, task_spec

        object.__setattr__(self, "task", task_id(self.task))
        spec = task_spec(self.task)
        if self.kind not in KINDS:
            raise UnknownNameError("dataset kind", self.kind, KINDS)
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.workers < 1:
            raise ConfigError(f"workers must be >= 1, got {self.workers}")
        if self.noise < 0:
            raise ConfigError(f"noise must be >= 0, got {self.noise}")
        check_collection_seeds(self.seed, self.episodes)
        check_split(spec, self.split)
        if self.perturb is not None and self.perturb not in spec.hooks:
            raise UnknownNameError("perturbation hook", self.perturb, spec.hooks, where=spec.id)
        if (self.kind == "dagger") != (self.policy is not None):
            raise ConfigError("a DAgger collection needs a policy, and only DAgger takes one "
                              f"(kind {self.kind!r}, policy {self.policy!r})")
        if self.checkpoint is not None and self.kind != "dagger":
            raise ConfigError("--checkpoint goes with --dagger POLICY")
        self._check_kind(spec)

    def _check_kind(self, spec: TaskSpec) -> None:
        if self.kind == "video":
            if "one_shot" not in spec.modes:
                raise ConfigError(
                    f"{spec.id} has no demonstration phase: --human-video needs a task with a "
                    f"one_shot mode (modes of {spec.id}: {', '.join(spec.modes)})"
                )
            object.__setattr__(self, "mode", "one_shot")
        elif self.mode not in spec.modes:
            raise UnknownNameError("mode", self.mode, spec.modes, where=spec.id)
        if self.policy is not None:
            from ltbench.core.registry import policy_entry_points

            if self.policy not in policy_entry_points():
                raise UnknownNameError("policy", self.policy, policy_entry_points())

    @property
    def spec(self) -> TaskSpec:
        from ltbench.core.registry import task_spec

        return task_spec(self.task)

    @property
    def hz(self) -> float:
        return float(self.control_hz or self.spec.default_control_hz)

    @property
    def dataset_id(self) -> str:
        label = self.kind if self.policy is None else f"{self.kind}-{self.policy}"
        if self.mode != "language" and self.kind != "video":
            label += f"-{self.mode}"
        if self.obs_mode != "state":
            label += f"-{self.obs_mode}"
        label = re.sub(r"[^-\w]", "_", f"{label}-{self.split}")
        return f"{NAMESPACE}/{self.task.removeprefix(NAMESPACE + '/')}/{label}-v{DATASET_VERSION}"

    def env_kwargs(self) -> dict[str, Any]:
        return {"mode": self.mode, "obs_mode": self.obs_mode, "control_hz": self.hz}

    def settings(self) -> dict[str, Any]:
        """Everything that decides the dataset's content (not ``out`` or ``workers``)."""
        doc = asdict(self)
        for key in ("out", "workers"):
            doc.pop(key)
        doc["control_hz"] = self.hz
        doc["dataset_id"] = self.dataset_id
        return doc


@dataclass
class CollectReport:
    """What a collection did."""

    dataset_id: str
    path: str
    status: str
    """``clean`` (collected from scratch), ``resumed`` (after a kill) or
    ``complete`` (it was already there; nothing collected)."""
    episodes: int
    resumed_episodes: int
    steps: int
    collected_steps: int
    wall_s: float
    steps_per_second: float
    workers: int
    success_rate: float
    mean_score: float
    correction_steps: int
    robot_steps: int
    correction_fraction: float
    robot_fraction: float
    interventions: int

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------- episodes
@dataclass(frozen=True)
class _Job:
    settings: dict[str, Any]
    staging: str


class _Worker:
    """One process's environment and policy, built once and reused."""

    def __init__(self, job: _Job) -> None:
        import ltbench

        s = job.settings
        self.settings, self.staging = s, Path(job.staging)
        self.env = ltbench.make(s["task"], mode=s["mode"], obs_mode=s["obs_mode"],
                                control_hz=s["control_hz"])
        self.configs = _split_configs(self.env, s["split"])
        self.policy: Any = None
        if s["kind"] == "expert":
            from ltbench.core.policy import make_policy

            self.policy = make_policy("expert", self.env, seed=s["seed"], noise=s["noise"])
        elif s["kind"] == "dagger":
            from ltbench.core.policy import make_policy

            kwargs: dict[str, Any] = {}
            if s["noise"]:
                kwargs["noise"] = s["noise"]
            if s["checkpoint"] is not None:
                kwargs["checkpoint"] = s["checkpoint"]
            self.policy = make_policy(s["policy"], self.env, seed=s["seed"], **kwargs)

    def close(self) -> None:
        self.env.close()

    def run(self, index: int) -> dict[str, Any]:
        s = self.settings
        seed = s["seed"] + index
        options: dict[str, Any] = {}
        if _spec(s["task"]).n_configs > 1:
            if self.configs:
                options["config"] = self.configs[index % len(self.configs)]
            else:
                options["split"] = s["split"]
        if s["perturb"] is not None:
            options["perturbations"] = [s["perturb"]]
        rec = _Recorder(s["kind"] == "dagger" or (s["kind"] == "expert" and bool(s["noise"])))
        obs, info = self.env.reset(seed=seed, options=options or None)
        config = int(getattr(self.env.unwrapped, "config", 0) or 0)
        if s["kind"] == "video":
            summary = self._video(rec, obs, info)
        else:
            summary = self._drive(rec, obs, info, seed)
        arrays = rec.arrays()
        meta = {"index": index, "seed": seed, "config": config, "kind": s["kind"],
                "policy": s["policy"] or ("expert" if s["kind"] == "expert" else ""),
                "sha256": hash_arrays(arrays), **summary}
        write_shard(self.staging / "episodes", index, arrays, meta)
        return meta

    def _drive(self, rec: _Recorder, obs: dict[str, Any], info: dict[str, Any],
               seed: int) -> dict[str, Any]:
        from ltbench.core.policy import batch_obs

        s, base = self.settings, cast(Any, self.env.unwrapped)
        self.policy.reset(seeds=[seed])
        dagger = Intervention(InterventionRule(**s["rule"]), s["control_hz"]) \
            if s["kind"] == "dagger" else None
        if dagger is not None:
            dagger.reset(int(info["stage"]))
        while True:
            action = np.asarray(self.policy.act(batch_obs(obs))[0], dtype=np.float32)
            correction, expert = False, None
            if rec.expert is not None and dagger is None:
                expert = self.policy.clean[0].copy()
            if dagger is not None:
                expert = np.asarray(base.expert_action(), dtype=np.float32)
                correction = dagger.step(action, expert, int(info["stage"]))
                if correction:
                    action = expert
            rec.add(obs, info, action, correction, expert)
            obs, reward, terminated, truncated, info = self.env.step(action)
            rec.step(float(reward), bool(terminated), bool(truncated))
            if terminated or truncated:
                break
        final_expert = None if rec.expert is None else np.zeros(ACTION_DIM, np.float32)
        rec.add(obs, info, None, False, final_expert)
        return _summary(rec, info, 0 if dagger is None else dagger.interventions)

    def _video(self, rec: _Recorder, obs: dict[str, Any], info: dict[str, Any]) -> dict[str, Any]:
        if int(obs["phase"]) != 1:
            raise ConfigError(f"{self.settings['task']} in mode {self.settings['mode']!r} does "
                              "not open with a demonstration phase (observation phase != 1)")
        zero = np.zeros(ACTION_DIM, np.float32)
        while True:
            nxt, reward, terminated, truncated, nxt_info = self.env.step(zero)
            ended = terminated or truncated or int(nxt["phase"]) != 1
            rec.add(obs, info, zero, False, None)
            if ended:
                # The robot-phase observation that ends the demonstration is not
                # stored: the last stored step is the last demonstration one.
                rec.drop_last_action()
                break
            rec.step(float(reward), False, False)
            obs, info = nxt, nxt_info
        if len(rec.actions) < 1:
            raise ConfigError("the demonstration phase lasted less than two observations")
        rec.truncations[-1] = True
        return _summary(rec, info, 0)


class _Recorder:
    """Observations, actions and infos of one episode, as lists until stacked."""

    def __init__(self, dagger: bool) -> None:
        self.obs: list[dict[str, Any]] = []
        self.infos: dict[str, list[Any]] = {k: [] for k in INFO_KEYS}
        self.actions: list[np.ndarray] = []
        self.rewards: list[float] = []
        self.terminations: list[bool] = []
        self.truncations: list[bool] = []
        self.expert: list[np.ndarray] | None = [] if dagger else None
        self.last_info: dict[str, Any] = {}

    def add(self, obs: dict[str, Any], info: dict[str, Any], action: np.ndarray | None,
            correction: bool, expert: np.ndarray | None) -> None:
        self.obs.append(obs)
        self.infos["stage"].append(int(info["stage"]))
        self.infos["phase"].append(int(obs["phase"]))
        self.infos["score"].append(float(info["score"]))
        self.infos["is_correction"].append(bool(correction))
        if action is not None:
            self.actions.append(action)
        if self.expert is not None and expert is not None:
            self.expert.append(expert)
        self.last_info = info

    def step(self, reward: float, terminated: bool, truncated: bool) -> None:
        self.rewards.append(reward)
        self.terminations.append(terminated)
        self.truncations.append(truncated)

    def drop_last_action(self) -> None:
        self.actions.pop()
        self.infos["is_correction"][-1] = False

    def arrays(self) -> dict[str, np.ndarray]:
        """Flat ``group/key`` arrays (the shard layout)."""
        out: dict[str, np.ndarray] = {}
        for key in self.obs[0]:
            values = [o[key] for o in self.obs]
            out[f"observations/{key}"] = (np.array([str(v) for v in values])
                                          if isinstance(values[0], str)
                                          else np.stack([np.asarray(v) for v in values]))
        out["actions"] = np.stack(self.actions).astype(np.float32)
        out["rewards"] = np.asarray(self.rewards, np.float64)
        out["terminations"] = np.asarray(self.terminations, bool)
        out["truncations"] = np.asarray(self.truncations, bool)
        dtypes = {"stage": np.int64, "phase": np.int64, "score": np.float64, "is_correction": bool}
        for key, values in self.infos.items():
            out[f"infos/{key}"] = np.asarray(values, dtypes[key])
        if self.expert is not None:
            out["infos/expert_action"] = np.stack(self.expert).astype(np.float32)
        return out


def _summary(rec: _Recorder, info: dict[str, Any], interventions: int) -> dict[str, Any]:
    corrections = int(np.sum(rec.infos["is_correction"]))
    return {"steps": len(rec.actions), "score": float(info["score"]),
            "success": bool(info.get("success", False)),
            "stages": json.dumps(list(info.get("stages", []))),
            "corrections": corrections, "interventions": int(interventions)}


def _spec(task: str) -> TaskSpec:
    from ltbench.core.registry import task_spec

    return task_spec(task)


# ---------------------------------------------------------------- collect
def collected(config: CollectConfig) -> bool:
    """Whether ``config``'s dataset is already complete under ``config.out``
    (:func:`collect` would collect nothing)."""
    return (dataset_path(config.out, config.dataset_id) / "data" / "metadata.json").exists()


def collect(config: CollectConfig, *, progress: bool = False,
            log: Log | None = None) -> CollectReport:
    """Collect ``config.episodes`` episodes into a Minari dataset under ``config.out``.

    Resumes a killed collection with the same settings, starts clean
    otherwise, and reports which through ``log`` and the report's ``status``.
    With ``workers > 1`` the episodes run in a ``spawn`` process pool, so a
    script that calls this needs the ``if __name__ == "__main__":`` guard.
    """
    say = log or (lambda _: None)
    out = Path(config.out)
    settings = config.settings()
    final = dataset_path(out, config.dataset_id)
    if collected(config):
        return _already_there(config, final, settings, say)
    staging = out / STAGING / config.dataset_id.replace("/", "__")
    status, done = _prepare_staging(staging, settings, config.episodes, say)
    shards = staging / "episodes"
    finished = set(done)
    todo = [i for i in range(config.episodes) if i not in finished]
    job = _Job(settings, str(staging))
    start = time.perf_counter()
    collected_steps = _run_jobs(job, todo, config, progress)
    wall = time.perf_counter() - start
    metas = [read_shard_meta(shard_path(shards, i)) for i in range(config.episodes)]
    ltbench_meta = _dataset_metadata(config, metas)
    import ltbench

    env = ltbench.make(config.task, **config.env_kwargs())
    try:
        path = publish(config.dataset_id, out, staging / "build", env,
                        (read_shard(shard_path(shards, i)) for i in range(config.episodes)),
                        ltbench_meta)
    finally:
        env.close()
    shutil.rmtree(staging)
    with contextlib.suppress(OSError):
        (out / STAGING).rmdir()
    return _report(config, path, status, len(done), metas, collected_steps, wall)


def _already_there(config: CollectConfig, final: Path, settings: dict[str, Any],
                   say: Log) -> CollectReport:
    meta = read_metadata(final)
    if meta.get("settings") != settings:
        raise DatasetError(f"a dataset with other settings exists at {final}; delete it or "
                           "choose another --out")
    staging = Path(config.out) / STAGING / config.dataset_id.replace("/", "__")
    if staging.exists():
        shutil.rmtree(staging)
    say(f"dataset {config.dataset_id} is already complete at {final}; nothing to collect")
    episodes = [
        {"steps": int(m["steps"]), "score": float(m["score"]), "success": bool(m["success"]),
         "corrections": int(m.get("corrections", 0)),
         "interventions": int(m.get("interventions", 0))}
        for m in episode_metadata(final)
    ]
    return _report(config, final, "complete", len(episodes), episodes, 0, 0.0)


def _prepare_staging(staging: Path, settings: dict[str, Any], episodes: int,
                     say: Log) -> tuple[str, list[int]]:
    manifest = staging / "manifest.json"
    if staging.exists():
        try:
            previous = json.loads(manifest.read_text())
        except (OSError, ValueError):
            previous = None
        if previous == settings:
            done = done_shards(staging / "episodes", episodes)
            say(f"resuming: {len(done)} of {episodes} episodes already collected in {staging}")
            return "resumed", done
        why = "other settings" if previous is not None else "no readable manifest"
        say(f"starting clean: discarded a partial collection with {why} in {staging}")
        shutil.rmtree(staging)
    else:
        say(f"starting clean: collecting {episodes} episode(s) in {staging}")
    (staging / "episodes").mkdir(parents=True)
    tmp = staging / ".manifest.json.tmp"
    tmp.write_text(json.dumps(settings, sort_keys=True))
    os.replace(tmp, manifest)
    return "clean", []


def _run_jobs(job: _Job, todo: list[int], config: CollectConfig, progress: bool) -> int:
    from tqdm import tqdm

    label = f"collect {config.kind} on {config.task}"
    bar = tqdm(total=len(todo), desc=label, file=sys.stderr, disable=not progress, leave=False,
               unit="ep")
    steps = 0
    try:
        if not todo:
            return 0
        if config.workers == 1 or len(todo) == 1:
            worker = _Worker(job)
            try:
                for i in todo:
                    steps += int(worker.run(i)["steps"])
                    bar.update(1)
            finally:
                worker.close()
            return steps
        ctx = multiprocessing.get_context("spawn")
        with ctx.Pool(min(config.workers, len(todo)), initializer=_init_worker,
                      initargs=(job, os.getpid())) as pool:
            for meta in pool.imap_unordered(_run_in_worker, todo):
                steps += int(meta["steps"])
                bar.update(1)
        return steps
    finally:
        bar.close()


_WORKER: _Worker | None = None


def _init_worker(job: _Job, parent: int) -> None:
    global _WORKER
    _WORKER = _Worker(job)
    die_with_parent(parent)


def _run_in_worker(index: int) -> dict[str, Any]:
    assert _WORKER is not None, "worker not initialised"
    return _WORKER.run(index)


def _dataset_metadata(config: CollectConfig, metas: list[dict[str, Any]]) -> dict[str, Any]:
    steps = sum(int(m["steps"]) for m in metas)
    corrections = sum(int(m["corrections"]) for m in metas)
    content = hashlib.sha256("".join(m["sha256"] for m in metas).encode()).hexdigest()
    descriptions = {
        "expert": "scripted-expert episodes",
        "video": "demonstration-phase episodes (observations only; actions are zeros)",
        "dagger": f"DAgger rollouts of {config.policy} with expert corrections",
    }
    return {
        "kind": config.kind, "env_id": config.task, "env_kwargs": config.env_kwargs(),
        "split": config.split, "seed_range": [config.seed, config.seed + config.episodes],
        "collection_seed_range": [COLLECTION_SEED_START, COLLECTION_SEED_STOP],
        "eval_seed_start": EVAL_SEED_START,
        "configs": sorted({int(m["config"]) for m in metas}),
        "noise": config.noise, "perturb": config.perturb, "policy": config.policy,
        "checkpoint": config.checkpoint,
        "intervention_rule": asdict(config.rule) if config.kind == "dagger" else None,
        "steps": steps, "correction_steps": corrections,
        "correction_fraction": corrections / max(steps, 1),
        "content_sha256": content, "settings": config.settings(),
        "algorithm": f"ltbench-{config.kind}" + (f"-{config.policy}" if config.policy else ""),
        "description": f"{config.task} {config.split}: {descriptions[config.kind]}",
        **dataset_provenance(),
    }


def _report(config: CollectConfig, path: Path, status: str, resumed: int,
            metas: Sequence[dict[str, Any]], collected_steps: int, wall: float) -> CollectReport:
    steps = sum(int(m["steps"]) for m in metas)
    corrections = sum(int(m["corrections"]) for m in metas)
    n = max(len(metas), 1)
    robot = steps - corrections if config.kind == "dagger" else 0
    return CollectReport(
        dataset_id=config.dataset_id, path=str(path), status=status, episodes=len(metas),
        resumed_episodes=resumed, steps=steps, collected_steps=collected_steps,
        wall_s=round(wall, 3), steps_per_second=collected_steps / wall if wall > 0 else 0.0,
        workers=config.workers, success_rate=sum(bool(m["success"]) for m in metas) / n,
        mean_score=sum(float(m["score"]) for m in metas) / n,
        correction_steps=corrections, robot_steps=robot,
        correction_fraction=corrections / max(steps, 1) if config.kind == "dagger" else 0.0,
        robot_fraction=robot / max(steps, 1) if config.kind == "dagger" else 0.0,
        interventions=sum(int(m.get("interventions", 0)) for m in metas),
    )

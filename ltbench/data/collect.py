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
  over by :class:`InterventionRule`; each step records whether its action
  was the robot's or the correction.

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
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from ltbench.core.errors import ConfigError, LtbenchError, UnknownNameError
from ltbench.core.processes import die_with_parent
from ltbench.core.seeds import (
    COLLECTION_SEED_START,
    COLLECTION_SEED_STOP,
    EVAL_SEED_START,
    check_collection_seeds,
)
from ltbench.core.types import ACTION_DIM, TaskSpec

NAMESPACE = "ltbench"
STAGING = ".ltbench-partial"
KINDS = ("expert", "video", "dagger")
INFO_KEYS = ("stage", "phase", "score", "is_correction")
DATASET_VERSION = 0
_SHARD_CHUNK = 16
"""Episodes added to the Minari storage per write while a dataset is built."""

Log = Callable[[str], None]


class DatasetError(LtbenchError):
    """A dataset that is missing, incomplete, or does not match what was asked."""


def check_split(spec: TaskSpec, split: str) -> None:
    """Raise unless ``split`` is one of the task's splits."""
    if split not in spec.split_sizes:
        raise UnknownNameError("split", split, spec.split_sizes, where=spec.id)


def _split_configs(env: Any, split: str) -> tuple[int, ...] | None:
    """The configuration ids of a split, if the task says (``split_configs(split)``)."""
    hook = getattr(env.unwrapped, "split_configs", None)
    return None if hook is None else tuple(int(c) for c in hook(split))


# ------------------------------------------------------- intervention rule
@dataclass(frozen=True)
class InterventionRule:
    """When the expert takes over from the driven policy, and when it hands back.

    While the policy drives, the expert takes over at a step when either

    - the policy's action has differed from the expert's by more than
      ``deviation`` (root mean square over the 16 action components, in
      action units) for ``patience_s`` seconds of consecutive steps, or
    - the stage (``info["stage"]``) has not advanced for ``stall_s`` seconds
      since it last changed or since the policy last got control back.

    The expert then drives for ``takeover_s`` seconds (that step included)
    and hands back; both counters restart. Seconds become steps at the
    task's control rate (``max(1, round(seconds * control_hz))``).
    """

    deviation: float = 0.3
    patience_s: float = 0.5
    stall_s: float = 8.0
    takeover_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("deviation", "patience_s", "stall_s", "takeover_s"):
            value = getattr(self, name)
            if not value > 0:
                raise ConfigError(f"intervention rule {name} must be > 0, got {value}")

    def steps(self, control_hz: float) -> tuple[int, int, int]:
        """``(patience, stall, takeover)`` in control steps."""
        patience, stall, takeover = (max(1, round(s * control_hz))
                                     for s in (self.patience_s, self.stall_s, self.takeover_s))
        return patience, stall, takeover


class Intervention:
    """:class:`InterventionRule` applied step by step in one episode."""

    def __init__(self, rule: InterventionRule, control_hz: float) -> None:
        self.rule = rule
        self.patience, self.stall, self.takeover = rule.steps(control_hz)
        self.reset(0)

    def reset(self, stage: int) -> None:
        self.streak = 0
        self.since_progress = 0
        self.stage = stage
        self.left = 0
        """Steps of expert control left (0 while the policy drives)."""
        self.interventions = 0

    def step(self, robot: np.ndarray, expert: np.ndarray, stage: int) -> bool:
        """Whether this step's action is the expert's correction."""
        if stage != self.stage:
            self.stage, self.since_progress = stage, 0
        if self.left > 0:
            self.left -= 1
            if self.left == 0:
                self.streak = self.since_progress = 0
            return True
        rms = float(np.sqrt(np.mean((np.asarray(robot, np.float64) - expert) ** 2)))
        self.streak = self.streak + 1 if rms > self.rule.deviation else 0
        self.since_progress += 1
        if self.streak >= self.patience or self.since_progress >= self.stall:
            self.interventions += 1
            self.left = self.takeover - 1
            if self.left == 0:
                self.streak = self.since_progress = 0
            return True
        return False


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
                "sha256": _hash_arrays(arrays), **summary}
        _write_shard(self.staging / "episodes", index, arrays, meta)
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


def _hash_arrays(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


# ------------------------------------------------------------------ shards
def _shard_path(folder: Path, index: int) -> Path:
    return folder / f"{index:07d}.npz"


def _write_shard(folder: Path, index: int, arrays: dict[str, np.ndarray],
                 meta: dict[str, Any]) -> None:
    """Write one episode atomically: a temporary file, flushed, then renamed."""
    folder.mkdir(parents=True, exist_ok=True)
    final = _shard_path(folder, index)
    tmp = folder / f".{final.name}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        members: dict[str, Any] = {"__meta__": np.array(json.dumps(meta)), **arrays}
        np.savez(f, **members)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)


def _read_shard(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("__meta__")))
    return arrays, meta


def _read_shard_meta(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        meta: dict[str, Any] = json.loads(str(z["__meta__"]))
    return meta


def _done_shards(folder: Path, episodes: int) -> list[int]:
    """Indices with a readable shard (an unreadable one is deleted)."""
    done = []
    for i in range(episodes):
        path = _shard_path(folder, i)
        if not path.exists():
            continue
        try:
            _read_shard_meta(path)
        except (OSError, ValueError, KeyError):
            path.unlink()
            continue
        done.append(i)
    return done


def _buffer(arrays: dict[str, np.ndarray], meta: dict[str, Any], episode_id: int) -> Any:
    from minari.data_collector import EpisodeBuffer

    observations: dict[str, Any] = {}
    infos: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        group, _, name = key.partition("/")
        if group == "observations":
            observations[name] = [str(v) for v in value] if value.dtype.kind == "U" else value
        elif group == "infos":
            infos[name] = value
    options = {"config": int(meta["config"])}
    return EpisodeBuffer(
        id=episode_id, seed=int(meta["seed"]), options=options, observations=observations,
        actions=arrays["actions"], rewards=list(arrays["rewards"]),
        terminations=list(arrays["terminations"]), truncations=list(arrays["truncations"]),
        infos=infos,
    )


# ------------------------------------------------------------- publishing
def dataset_path(out: str | os.PathLike[str], dataset_id: str) -> Path:
    """Where a dataset lives under a Minari datasets root (``data/`` inside)."""
    return Path(out) / dataset_id


def find_datasets(root: str | os.PathLike[str]) -> list[Path]:
    """Every dataset folder (holding ``data/metadata.json``) under ``root``."""
    root = Path(root)
    if (root / "data" / "metadata.json").exists():
        return [root]
    return sorted(p.parent.parent for p in root.glob("**/data/metadata.json")
                  if STAGING not in p.parts)


def resolve_dataset(path: str | os.PathLike[str]) -> Path:
    """A dataset folder from itself, its ``data/`` folder, or a root holding one."""
    p = Path(path)
    if p.name == "data" and (p / "metadata.json").exists():
        p = p.parent
    found = find_datasets(p) if p.exists() else []
    if len(found) != 1:
        listed = ", ".join(map(str, found))
        what = "no dataset" if not found else f"{len(found)} datasets ({listed})"
        raise DatasetError(f"{path}: {what}; give one dataset's folder")
    return found[0]


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``ltbench`` metadata of a complete dataset (raises if incomplete)."""
    folder = resolve_dataset(path)
    doc = json.loads((folder / "data" / "metadata.json").read_text())
    meta = doc.get("ltbench")
    if not isinstance(meta, dict) or not meta.get("complete"):
        raise DatasetError(f"{folder} is not a complete ltbench dataset")
    if int(doc.get("total_episodes", -1)) != int(meta["episodes"]):
        raise DatasetError(f"{folder} holds {doc.get('total_episodes')} episodes, its metadata "
                           f"says {meta['episodes']}: incomplete")
    return dict(meta)


@contextlib.contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def _publish(
    dataset_id: str, out: Path, build: Path, env: Any,
    episodes: Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]], ltbench_meta: dict[str, Any],
) -> Path:
    """Build a Minari dataset in ``build`` and move it to ``out`` in one rename."""
    import minari

    if build.exists():
        shutil.rmtree(build)
    build.mkdir(parents=True)
    dataset: Any = None
    metas: list[dict[str, Any]] = []
    pending: list[Any] = []

    def flush() -> None:
        nonlocal dataset
        if not pending:
            return
        if dataset is None:
            with _datasets_root(build), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*(author_email|eval_env).*")
                dataset = minari.create_dataset_from_buffers(
                    dataset_id, list(pending), env=env, algorithm_name=ltbench_meta["algorithm"],
                    author="ltbench collect", author_email="",
                    code_permalink=f"ltbench {ltbench_meta['ltbench_version']} "
                                   f"({ltbench_meta['code_revision']})",
                    description=ltbench_meta["description"], jpeg_encoding=False,
                )
        else:
            dataset.storage.update_episodes(list(pending))
        pending.clear()

    for arrays, meta in episodes:
        pending.append(_buffer(arrays, meta, len(metas)))
        metas.append(_episode_attrs(meta))
        if len(pending) >= _SHARD_CHUNK:
            flush()
    flush()
    assert dataset is not None, "no episodes to publish"
    dataset.storage.update_episode_metadata(metas, range(len(metas)))
    dataset.storage.update_metadata({"ltbench": {**ltbench_meta, "episodes": len(metas),
                                                 "complete": True}})
    built = build / dataset_id
    final = dataset_path(out, dataset_id)
    final.parent.mkdir(parents=True, exist_ok=True)
    _copy_namespace_metadata(build, out, dataset_id)
    os.replace(built, final)
    return final


def _episode_attrs(meta: dict[str, Any]) -> dict[str, Any]:
    keep = ("config", "kind", "policy", "score", "success", "steps", "stages", "corrections",
            "interventions", "sha256", "source")
    return {k: meta[k] for k in keep if k in meta}


def _copy_namespace_metadata(build: Path, out: Path, dataset_id: str) -> None:
    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        src = build.joinpath(*parts[:depth], "namespace_metadata.json")
        dst = out.joinpath(*parts[:depth], "namespace_metadata.json")
        if src.exists() and not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)


# ---------------------------------------------------------------- collect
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
    if (final / "data" / "metadata.json").exists():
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
    metas = [_read_shard_meta(_shard_path(shards, i)) for i in range(config.episodes)]
    ltbench_meta = _dataset_metadata(config, metas)
    import ltbench

    env = ltbench.make(config.task, **config.env_kwargs())
    try:
        path = _publish(config.dataset_id, out, staging / "build", env,
                        (_read_shard(_shard_path(shards, i)) for i in range(config.episodes)),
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
        for m in _episode_metadata(final)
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
            done = _done_shards(staging / "episodes", episodes)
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
        **_dataset_provenance(),
    }


def _dataset_provenance() -> dict[str, str]:
    """:func:`ltbench.core.results.provenance` without the host's name: a dataset is
    shared, and where it was collected is nobody's business."""
    from ltbench.core.results import provenance

    return {k: v for k, v in provenance().items() if k != "hostname"}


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


# ------------------------------------------------------------------ reading
def _episode_metadata(folder: Path) -> list[dict[str, Any]]:
    from minari.dataset.minari_storage import MinariStorage

    storage = MinariStorage.read(folder / "data")
    return [dict(m) for m in storage.get_episode_metadata(range(storage.total_episodes))]


def iterate_raw(path: str | os.PathLike[str]) -> Iterator[tuple[Any, dict[str, Any]]]:
    """``(minari EpisodeData, episode metadata)`` for each episode of a complete dataset."""
    import minari

    folder = resolve_dataset(path)
    read_metadata(folder)
    dataset = minari.MinariDataset(folder / "data")
    metas = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    for episode, meta in zip(dataset.iterate_episodes(), metas, strict=True):
        yield episode, _plain(meta)


def _plain(value: Any) -> Any:
    """numpy scalars (as h5py returns attributes) as Python values, recursively."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value.item() if isinstance(value, np.generic) else value


def _raw_to_shard(episode: Any, meta: dict[str, Any], source: str) -> tuple[
        dict[str, np.ndarray], dict[str, Any]]:
    arrays: dict[str, np.ndarray] = {}
    for key, value in episode.observations.items():
        arrays[f"observations/{key}"] = (np.array(value) if isinstance(value, list)
                                         else np.asarray(value))
    for key, value in (episode.infos or {}).items():
        arrays[f"infos/{key}"] = np.asarray(value)
    arrays["actions"] = np.asarray(episode.actions)
    arrays["rewards"] = np.asarray(episode.rewards)
    arrays["terminations"] = np.asarray(episode.terminations)
    arrays["truncations"] = np.asarray(episode.truncations)
    config = meta.get("options", {}).get("config", meta.get("config", 0))
    return arrays, {**meta, "config": int(config), "seed": int(meta["seed"]),
                    "source": meta.get("source", source)}


# ----------------------------------------------------------------- upgrade
OLD_ROOTS = ("envs", "baselines", "robottt", "leaderboard")
"""The top-level names ltbench's plugins were installed under before 0.1.1,
when they moved under ``ltbench`` (``envs.relay:RelayEnv`` is now
``ltbench.envs.relay:RelayEnv``)."""


def upgrade_entry_points(root: str | os.PathLike[str]) -> list[Path]:
    """Rewrite the env entry point that Minari recorded in every dataset under
    ``root`` from a pre-0.1.1 top-level name to its name under ``ltbench``, so
    that ``recover_environment()`` builds the task again. Returns the
    datasets it changed (a dataset already upgraded is left alone)."""
    changed = []
    for meta_path in sorted(Path(root).rglob("data/metadata.json")):
        doc = json.loads(meta_path.read_text())
        spec = json.loads(doc["env_spec"]) if isinstance(doc.get("env_spec"), str) else {}
        entry = str(spec.get("entry_point") or "")
        if entry.split(".")[0] not in OLD_ROOTS:
            continue
        spec["entry_point"] = f"ltbench.{entry}"
        doc["env_spec"] = json.dumps(spec)
        tmp = meta_path.with_name(meta_path.name + ".tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, meta_path)
        changed.append(meta_path.parent.parent)
    return changed


# ------------------------------------------------------------------- merge
def merge_datasets(sources: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
                   name: str = "dagger-pool", log: Log | None = None) -> Path:
    """Pool complete datasets of one task, split and observation layout into one.

    The paper's DAgger pool is two collections (one per base policy) merged:
    episodes keep their metadata (``policy`` names the base policy) and gain
    ``source`` (their dataset id). Written as ``ltbench/<task>/<name>-<split>-v0``.
    """
    import ltbench

    if len(sources) < 2:
        raise ConfigError(f"merge needs at least two datasets, got {len(sources)}")
    if not re.fullmatch(r"[-\w]+", name):
        raise ConfigError(f"a dataset name may hold letters, digits, '-' and '_'; got {name!r}")
    folders = [resolve_dataset(s) for s in sources]
    metas = [read_metadata(f) for f in folders]
    first = metas[0]
    for folder, meta in zip(folders[1:], metas[1:], strict=True):
        for key in ("env_id", "env_kwargs", "split"):
            if meta[key] != first[key]:
                raise DatasetError(f"cannot merge {folder}: its {key} {meta[key]!r} differs from "
                                   f"{first[key]!r} of {folders[0]}")
    ids = [str(m["settings"]["dataset_id"]) for m in metas]
    dataset_id = (f"{NAMESPACE}/{first['env_id'].removeprefix(NAMESPACE + '/')}/"
                  f"{name}-{first['split']}-v{DATASET_VERSION}")
    out = Path(out)
    if (dataset_path(out, dataset_id) / "data").exists():
        raise DatasetError(f"{dataset_path(out, dataset_id)} exists; delete it or choose another "
                           "--out or --name")

    def episodes() -> Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]]:
        for folder, source in zip(folders, ids, strict=True):
            for episode, meta in iterate_raw(folder):
                yield _raw_to_shard(episode, meta, source)


    steps = sum(int(m["steps"]) for m in metas)
    corrections = sum(int(m["correction_steps"]) for m in metas)
    kinds = {m["kind"] for m in metas}
    merged = {
        "kind": kinds.pop() if len(kinds) == 1 else "mixed", "env_id": first["env_id"],
        "env_kwargs": first["env_kwargs"], "split": first["split"],
        "seed_range": None, "collection_seed_range": [COLLECTION_SEED_START, COLLECTION_SEED_STOP],
        "eval_seed_start": EVAL_SEED_START,
        "configs": sorted({c for m in metas for c in m["configs"]}),
        "policy": sorted({str(m["policy"]) for m in metas}), "sources": metas,
        "steps": steps, "correction_steps": corrections,
        "correction_fraction": corrections / max(steps, 1),
        "content_sha256": hashlib.sha256("".join(m["content_sha256"] for m in metas).encode())
        .hexdigest(),
        "settings": {"dataset_id": dataset_id, "merged": ids},
        "algorithm": "ltbench-merge", "description": f"merge of {', '.join(ids)}",
        **_dataset_provenance(),
    }
    env = ltbench.make(first["env_id"], **first["env_kwargs"])
    staging = out / STAGING / (dataset_id.replace("/", "__") + ".merge")
    try:
        path = _publish(dataset_id, out, staging, env, episodes(), merged)
    finally:
        env.close()
        shutil.rmtree(staging, ignore_errors=True)
        with contextlib.suppress(OSError):
            (out / STAGING).rmdir()
    if log is not None:
        log(f"merged {len(folders)} datasets ({steps} steps, correction fraction "
            f"{merged['correction_fraction']:.3f}) into {path}")
    return path

"""``ltbench sweep``: policies x tasks x modes x perturbations x context lengths x
training seeds, each cell trained (or taken from the checkpoint cache) and
evaluated, one results-CSV row per episode (DESIGN 7).

A sweep is a TOML file or the same keys as flags (a flag overrides the file)::

    preset = "tiny"                      # tiny | small | paper
    policies = ["robottt", "gdn", "single_step", "expert"]
    tasks = ["Relay-v0"]
    modes = ["language"]                 # a task/mode pair the task lacks is skipped
    perturbations = ["none"]             # "none" (no perturbation) or hook names
    context_lengths = [4, 16, 64]        # default: the preset's
    train_seeds = [0]                    # default: range(preset.training_seeds)
    episodes = 20                        # per cell; default: the preset's
    steps = 800                          # training steps; default: the preset's plan
    out = "sweep_out"
    backend = "local"                    # or "ray" (with address = "ray://..." or "auto")
    workers = 2

    [variants.robottt_linear]            # a policy under its own label (the
    policy = "robottt"                   # results' policy column), with options
    policy_options = { fast_model = "linear" }

Cells: a sequence policy (a registered policy not in :data:`FIXED_CONTEXT`)
gets one cell per context length and training seed; single_step, history and
oracle_stage one per training seed (context as :data:`FIXED_CONTEXT` says);
random and expert, which are not trained, one in all (``train_seed`` empty).
Every cell plays the same evaluation seeds, ``eval_seed .. eval_seed +
episodes - 1`` (evaluation seeds never overlap collection seeds), on the
``split`` configurations (default ``test``).

Checkpoints are cached under ``$LTBENCH_CACHE/checkpoints`` (default
``~/.cache/ltbench``), one folder per :class:`Training`, named by a hash of
everything that decides it: policy and its options, task, preset, context
length, post-training context, training seed, observation mode, training
steps, the training data, the checkpoint it starts from, and the code
version (:func:`code_version`: ltbench's version and a hash of the source
that trains). A folder counts once its ``sweep_training.json`` is written,
after training; training holds an ``flock`` on the key, so two sweeps (or
two workers) never train the same key at once.

Results: ``OUT/results.csv`` through :func:`ltbench.core.results.append_rows`
(one atomic append per episode). A rerun reads the rows already there and
plays only the missing episodes (a row's key is :data:`ltbench.core.results.KEY_COLUMNS`;
``config`` is left out of the match because the environment draws it from
the evaluation seed), so a killed sweep resumes with nothing lost and
nothing counted twice. Rows from several machines merge by concatenation:
``cat`` their CSVs without the second header (``tail -n +2 b.csv >>
a.csv``), or pass them all to ``ltbench report``, which counts each episode
key once.

Beside the CSV, ``OUT/cells.jsonl`` records, per cell and run, which
process ran it (backend, pid, hostname and, under Ray, the worker and node
id and that the process was a Ray worker), whether it trained or reused the
cache, and its error if it failed: a failing cell is recorded and the sweep
goes on (exit code 1 at the end). ``OUT/sweeps.jsonl`` records each run
of a sweep into the folder: its specification, cells, backend and code
version.

Backends: ``local`` (default), a :class:`concurrent.futures.ProcessPoolExecutor`
of ``spawn``-started workers that die with the parent (``PR_SET_PDEATHSIG``
where Linux offers it, and a thread that polls ``os.getppid()``
everywhere), each writing its rows as episodes finish; and ``ray``, one Ray
task per training, whose rows travel to the driver one by one as their
episodes end (on a Ray queue), and the driver writes them (Ray workers may
sit on other machines), so a killed worker loses none of the episodes it
played. Without ``--address`` Ray starts a
local instance on loopback (``127.0.0.1``, no dashboard, usage stats off);
when Ray is already initialised in the process the sweep uses that
instance and leaves it running.

Probes: with ``probe = true`` every trained cell also runs the memory
probe, once per checkpoint: :data:`PROBE_ENTRY` (``ltbench.evaluation.probe:run_probe``)
is called with the keyword arguments it declares among ``task``,
``checkpoint``, ``mode``, ``obs_mode``, ``control_hz``, ``preset``,
``context_length``, ``seed`` (the cell's first evaluation seed),
``train_seed`` and ``episodes`` (``probe_episodes``, when set). Its result
(a mapping, or an object with a ``document`` mapping) is written to
``OUT/probes/<training>.json`` and named in ``cells.jsonl``; a probe that
raises is recorded there as ``{"error": ...}`` and evaluation goes on, and
a rerun probes only checkpoints without a file. When the entry cannot be
imported, a sweep that asks for probes is refused before it starts
(:func:`probe_available` says whether it can).
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import importlib.util
import inspect
import json
import multiprocessing
import os
import platform
import resource
import shutil
import sys
import time
import tomllib
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import FIXED_CONTEXT
from ltbench.core.processes import WATCH_S, die_with_parent
from ltbench.core.results import KEY_COLUMNS, append_rows, read_rows, row_key
from ltbench.core.seeds import EVAL_SEED_START

UNTRAINED = ("random", "expert")
PRIVILEGED = ("oracle_stage",)
"""Policies that read the privileged observation (the stage index)."""
BACKENDS = ("local", "ray")
DATA_KINDS = ("expert", "expert+perturbations", "one_shot", "path", "dagger")
DEFAULT_EPISODES = 20
PREFIX_ENVS = 4
"""Environments a prefix cell's takeovers play in, batched through the policy."""
DEFAULT_SPLIT = "test"
PROBE_ENTRY = "ltbench.evaluation.probe:run_probe"
MARKER = "sweep_training.json"
TRAINING_OPTIONS = ("model", "policy_options", "train_options", "loader_options")
"""Variant fields passed to :func:`ltbench.learning.pipeline.train_policy` as keyword
arguments of the same name (only when not empty)."""
TRAINING_CODE = ("ltbench.core", "ltbench.learning", "ltbench.data", "ltbench.envs",
                 "ltbench.baselines", "ltbench.robottt")
"""The packages whose source can change a checkpoint (and ``ltbench/__init__.py``),
hashed file by file into :func:`code_version`; evaluation, experiments,
reporting, the bench and the command line cannot."""
LIBRARIES = ("torch", "numpy", "mujoco", "gymnasium")
"""Libraries whose version is part of :func:`code_version`: a checkpoint
trained under another version of one of them is trained anew."""


# ---------------------------------------------------------------- the spec
def _frozen(mapping: Mapping[str, Any] | None) -> tuple[tuple[str, Any], ...]:
    return tuple(sorted((mapping or {}).items()))


@dataclass(frozen=True)
class DataSpec:
    """What a policy trains on.

    ``expert``: the preset's expert demonstrations (``episodes`` overrides
    their number); ``expert+perturbations``: those pooled with
    ``perturbed`` expert episodes that each fire one of ``hooks`` (the
    expert recovers: the paper's co-training on perturbation data);
    ``one_shot``: noise-free expert episodes of the task's ``one_shot``
    mode, whose demonstration phase is context with its loss masked;
    ``path``: a dataset folder (e.g. a DAgger pool), keyed by its content
    hash; ``dagger``: those expert demonstrations pooled with ``rollouts``
    DAgger episodes (as many as the demonstrations by default) that the
    ``driver`` variant's checkpoint of the same task and training seed
    drives and the scripted expert corrects (:class:`ltbench.data.dagger.InterventionRule`'s
    defaults), collected on seeds 500,000 above the demonstrations'. The
    pool is keyed by the driver's training, so a retrained driver makes a
    new pool.
    """

    kind: str = "expert"
    episodes: int | None = None
    hooks: tuple[str, ...] = ()
    perturbed: int | None = None
    path: str | None = None
    driver: str | None = None
    rollouts: int | None = None

    def __post_init__(self) -> None:
        if self.kind not in DATA_KINDS:
            raise UnknownNameError("training data kind", self.kind, DATA_KINDS)
        if self.kind == "path" and not self.path:
            raise ConfigError("training data of kind 'path' needs `path`")
        if self.kind == "expert+perturbations" and not self.hooks:
            raise ConfigError("training data 'expert+perturbations' needs `hooks`")
        if (self.kind == "dagger") != (self.driver is not None):
            raise ConfigError("training data 'dagger' needs a `driver` (a variant label of the "
                              f"sweep), and only it takes one (kind {self.kind!r}, driver "
                              f"{self.driver!r})")
        if self.rollouts is not None and self.kind != "dagger":
            raise ConfigError("`rollouts` goes with training data of kind 'dagger'")
        for name in ("episodes", "perturbed", "rollouts"):
            value = getattr(self, name)
            if value is not None and value < 2:
                raise ConfigError(f"Got {value} for `{name}` of the training data; need >= 2 "
                                  "(one is held out)")

    def identity(self) -> dict[str, Any]:
        """What decides the data's content (a dataset path by its content hash)."""
        d: dict[str, Any] = {k: v for k, v in asdict(self).items() if k != "path"
                             and (v is not None or k not in ("driver", "rollouts"))}
        if self.path is not None:
            from ltbench.data.datasets import read_metadata

            d["content_sha256"] = read_metadata(self.path).get("content_sha256")
        return d


@dataclass(frozen=True)
class Variant:
    """A policy as a sweep runs it: a registered ``policy`` under its own label.

    ``model`` (model-config overrides), ``policy_options`` (the policy
    factory's keyword arguments when training), ``train_options``
    (:class:`ltbench.learning.train.TrainConfig` fields) and ``loader_options``
    (:class:`ltbench.learning.loader.SequenceLoader` ``mode`` and ``pair_video``) go
    to training; ``eval_options`` to the policy at evaluation (e.g.
    ``commit``). ``init`` names another label of the sweep: this variant
    starts from that one's checkpoint of the same task, context length and
    seed. ``data`` replaces the sweep's training data.
    """

    name: str
    policy: str
    model: Mapping[str, Any] = field(default_factory=dict)
    policy_options: Mapping[str, Any] = field(default_factory=dict)
    train_options: Mapping[str, Any] = field(default_factory=dict)
    loader_options: Mapping[str, Any] = field(default_factory=dict)
    eval_options: Mapping[str, Any] = field(default_factory=dict)
    init: str | None = None
    data: DataSpec | None = None
    obs_mode: str | None = None

    @property
    def trained(self) -> bool:
        return self.policy not in UNTRAINED

    @property
    def sequence(self) -> bool:
        return self.policy not in FIXED_CONTEXT

    @property
    def observation_mode(self) -> str:
        return self.obs_mode or ("privileged" if self.policy in PRIVILEGED else "state")

    def training_options(self) -> dict[str, dict[str, Any]]:
        return {k: dict(getattr(self, k)) for k in TRAINING_OPTIONS if getattr(self, k)}


@dataclass(frozen=True)
class Training:
    """Everything that determines a checkpoint; :meth:`key` hashes it."""

    policy: str
    task: str
    preset: str
    context_length: int
    train_seed: int
    obs_mode: str
    steps: int
    data: DataSpec
    code_version: str
    options: tuple[tuple[str, Any], ...] = ()
    """The variant's training options (:data:`TRAINING_OPTIONS`), sorted."""
    init: Training | None = None
    post_training_context: int | None = None
    driver: Training | None = None
    """The training whose checkpoint drives the DAgger rollouts of ``data``
    (kind ``dagger``)."""

    def identity(self) -> dict[str, Any]:
        extra = {} if self.driver is None else {"driver": self.driver.key()}
        return {**extra,
            "policy": self.policy, "task": self.task, "preset": self.preset,
            "context_length": self.context_length, "train_seed": self.train_seed,
            "obs_mode": self.obs_mode, "steps": self.steps, "data": self.data.identity(),
            "code_version": self.code_version, "options": dict(self.options),
            "init": None if self.init is None else self.init.key(),
            "post_training_context": self.post_training_context,
        }

    def key(self) -> str:
        text = json.dumps(self.identity(), sort_keys=True, separators=(",", ":"), default=str)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    @property
    def dirname(self) -> str:
        short = self.task.removeprefix("ltbench/")
        return f"{self.policy}-{short}-L{self.context_length}-s{self.train_seed}-{self.key()}"


@dataclass(frozen=True)
class Cell:
    """One evaluated condition: a variant on a task in a mode, perturbation,
    context length and training seed, over ``episodes`` evaluation seeds."""

    label: str
    policy: str
    task: str
    mode: str
    perturbation: str
    context_length: int
    train_seed: int | None
    eval_seeds: tuple[int, ...]
    split: str
    obs_mode: str
    control_hz: int
    preset: str
    training: Training | None = None
    eval_options: tuple[tuple[str, Any], ...] = ()
    prefix: str | None = None
    """The sweep's ``prefix`` rule: the cell plays expert-prefix takeovers."""

    @property
    def cell_id(self) -> str:
        short = self.task.removeprefix("ltbench/")
        seed = "-" if self.train_seed is None else self.train_seed
        takeover = "" if self.prefix is None else f"|prefix:{self.prefix}"
        return (f"{self.label}|{short}|{self.mode}|{self.perturbation or 'none'}|"
                f"L{self.context_length}|s{seed}|{self.split}{takeover}")

    @property
    def setting(self) -> dict[str, Any]:
        """The cell's :data:`ltbench.core.results.SETTING_COLUMNS`."""
        return {"control_hz": self.control_hz, "obs_mode": self.obs_mode, "preset": self.preset,
                "train_steps": None if self.training is None else self.training.steps}

    def row_identity(self, eval_seed: int, takeover_stage: str = "") -> dict[str, Any]:
        return {"task": self.task, "split": self.split, "mode": self.mode,
                "perturbation": self.perturbation, "policy": self.label,
                "context_length": self.context_length,
                "train_seed": "" if self.train_seed is None else self.train_seed,
                "eval_seed": eval_seed, **self.setting,
                "prefix": "expert" if takeover_stage else "", "takeover_stage": takeover_stage}


def resume_key(row: Mapping[str, Any]) -> tuple[str, ...]:
    """:func:`ltbench.core.results.row_key` without ``config`` (the env draws it
    from the evaluation seed, so the cell and seed already fix it)."""
    return tuple(v for c, v in zip(KEY_COLUMNS, row_key(row), strict=True) if c != "config")


@dataclass(frozen=True)
class SweepSpec:
    """A sweep, checked on construction (errors name the field and its valid values)."""

    policies: tuple[str, ...]
    tasks: tuple[str, ...] = ("Relay-v0",)
    modes: tuple[str, ...] = ("language",)
    perturbations: tuple[str, ...] = ("",)
    context_lengths: tuple[int, ...] = ()
    train_seeds: tuple[int, ...] = ()
    episodes: int | None = None
    preset: str = "tiny"
    steps: int | None = None
    data: DataSpec = field(default_factory=DataSpec)
    eval_seed: int = EVAL_SEED_START
    split: str = DEFAULT_SPLIT
    post_training_context: int | None = None
    probe: bool = False
    probe_episodes: int | None = None
    prefix: str | None = None
    """Play expert-prefix takeovers instead of full episodes: ``all``,
    ``first``, ``last`` or a stage name (:func:`ltbench.evaluation.takeover.takeover_plan`)
    over the expert's episodes of the cell's evaluation seeds."""
    variants: Mapping[str, Variant] = field(default_factory=dict)

    def __post_init__(self) -> None:
        from ltbench.core.presets import preset
        from ltbench.core.seeds import check_eval_seeds

        preset(self.preset)
        if not self.policies:
            raise ConfigError("a sweep needs at least one policy (`policies`)")
        if not self.tasks:
            raise ConfigError("a sweep needs at least one task (`tasks`)")
        for name, values in (("context_lengths", self.context_lengths),
                             ("episodes", () if self.episodes is None else (self.episodes,)),
                             ("steps", () if self.steps is None else (self.steps,))):
            bad = [v for v in values if not isinstance(v, int) or v < 1]
            if bad:
                raise ConfigError(f"Got {bad} for `{name}`; need integers >= 1")
        check_eval_seeds(self.eval_seed, self.episodes or 1)
        if self.split not in ("train", "test"):
            raise UnknownNameError("split", self.split, ("train", "test"))
        self._check_policies()
        self._check_conditions()
        if self.prefix is not None and (not isinstance(self.prefix, str) or not self.prefix):
            raise ConfigError(f"Got {self.prefix!r} for `prefix`; need all, first, last or a "
                              "stage name")
        if self.probe and not probe_available():
            raise ConfigError(f"probe = true but the probe entry {PROBE_ENTRY!r} cannot be "
                              "imported")

    def _check_policies(self) -> None:
        from ltbench.core.registry import policy_entry_points

        registered = policy_entry_points()
        for label in self.policies:
            v = self.variant(label)
            if v.policy not in registered:
                raise UnknownNameError("policy", v.policy, registered)
            if v.init is not None and v.init not in self.policies:
                raise ConfigError(f"variant {label!r} starts from {v.init!r}, which is not "
                                  f"one of the sweep's policies {list(self.policies)}")
            driver = (v.data or self.data).driver
            if driver is not None and (driver not in self.policies
                                       or not self.variant(driver).trained or driver == label):
                raise ConfigError(f"variant {label!r}'s DAgger data is driven by {driver!r}, "
                                  "which is not another trained policy of the sweep "
                                  f"{list(self.policies)}")
            if v.training_options() and not v.trained:
                raise ConfigError(f"variant {label!r}: {v.policy} is not trained; it takes no "
                                  f"{sorted(v.training_options())}")
            missing = sorted(set(v.training_options()) - train_policy_options())
            if missing:
                raise ConfigError(
                    f"variant {label!r} needs ltbench.learning.pipeline.train_policy to take "
                    f"{missing}, which this version does not (it takes "
                    f"{sorted(train_policy_options()) or 'none of them'})")

    def _check_conditions(self) -> None:
        from ltbench.core.registry import task_spec

        specs = [task_spec(t) for t in self.tasks]
        for mode in self.modes:
            if not any(mode in s.modes for s in specs):
                raise UnknownNameError("mode", mode, sorted({m for s in specs for m in s.modes}))
        for hook in self.perturbations:
            if hook and not any(hook in s.hooks for s in specs):
                raise UnknownNameError("perturbation", hook,
                                       sorted({h for s in specs for h in s.hooks}))

    def variant(self, label: str) -> Variant:
        return self.variants.get(label) or Variant(label, label)

    # ------------------------------------------------------------ expansion
    def cells(self) -> list[Cell]:
        """Every cell, in a stable order (policies, tasks, modes, perturbations,
        context lengths, training seeds)."""
        from ltbench.core.presets import preset
        from ltbench.core.registry import task_id, task_spec

        p = preset(self.preset)
        contexts = self.context_lengths or p.context_lengths
        seeds = self.train_seeds or tuple(range(p.training_seeds))
        out: list[Cell] = []
        for label in self.policies:
            v = self.variant(label)
            for task in map(task_id, self.tasks):
                spec = task_spec(task)
                limit = spec.max_episode_steps(p.control_hz)
                lengths = (tuple(sorted({min(L, limit) for L in contexts})) if v.sequence
                           else (FIXED_CONTEXT[v.policy],))
                train_seeds: Sequence[int | None] = seeds if v.trained else (None,)
                for mode in (m for m in self.modes if m in spec.modes):
                    for hook in (h for h in self.perturbations if not h or h in spec.hooks):
                        for length in lengths:
                            for seed in train_seeds:
                                out.append(self._cell(v, task, mode, hook, length, seed))
        return out

    def _cell(self, v: Variant, task: str, mode: str, hook: str, length: int,
              seed: int | None) -> Cell:
        from ltbench.core.presets import preset

        p = preset(self.preset)
        short = task.removeprefix("ltbench/")
        n = self.episodes or p.eval_episodes.get(f"{short}/{mode}") or p.eval_episodes.get(
            short, DEFAULT_EPISODES)
        training = None if seed is None else self.training(v, task, length, seed)
        return Cell(label=v.name, policy=v.policy, task=task, mode=mode, perturbation=hook,
                    context_length=length, train_seed=seed,
                    eval_seeds=tuple(range(self.eval_seed, self.eval_seed + n)),
                    split=self.split, obs_mode=v.observation_mode, control_hz=p.control_hz,
                    preset=p.name, training=training, eval_options=_frozen(v.eval_options),
                    prefix=self.prefix)

    def training(self, v: Variant, task: str, length: int, seed: int) -> Training:
        """The :class:`Training` of variant ``v`` on ``task`` at ``length``, ``seed``."""
        from ltbench.learning.pipeline import PLANS

        init = None
        if v.init is not None:
            parent = self.variant(v.init)
            init = self.training(parent, task, length if parent.sequence
                                 else FIXED_CONTEXT[parent.policy], seed)
        data = v.data or self.data
        driver = None
        if data.driver is not None:
            lead = self.variant(data.driver)
            driver = self.training(lead, task, length if lead.sequence
                                   else FIXED_CONTEXT[lead.policy], seed)
        options = tuple(sorted((k, _frozen(d)) for k, d in v.training_options().items()))
        base = Training(
            policy=v.policy, task=task, preset=self.preset,
            context_length=length if v.sequence else 1, train_seed=seed,
            obs_mode=v.observation_mode, steps=self.steps or PLANS[self.preset].steps,
            data=data, code_version=code_version(), options=options, init=init,
            driver=driver)
        post = self.post_training_context
        # A fine-tune of a sequence policy (DAgger arms) trains once; a
        # sequence policy started from a single-step base is pretrained at
        # ``length`` and then post-trained like one trained from scratch.
        tuned = v.init is not None and self.variant(v.init).sequence
        if post is None or not v.sequence or post == length or tuned:
            return base
        return replace(base, context_length=post, init=base, post_training_context=post)

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["variants"] = {k: asdict(v) for k, v in self.variants.items()}
        return d


# ----------------------------------------------------- configuration input
SPEC_KEYS = tuple(f for f in SweepSpec.__dataclass_fields__ if f != "variants")
RUN_KEYS = ("out", "backend", "address", "workers")


@dataclass(frozen=True)
class RunOptions:
    out: str = "sweep_out"
    backend: str = "local"
    address: str | None = None
    workers: int = 2

    def __post_init__(self) -> None:
        if self.backend not in BACKENDS:
            raise UnknownNameError("backend", self.backend, BACKENDS)
        if self.workers < 1:
            raise ConfigError(f"Got {self.workers} for `workers`; need >= 1")
        if self.address is not None and self.backend != "ray":
            raise ConfigError("`address` is a Ray cluster's; it needs backend = 'ray'")


def _perturbation(name: str) -> str:
    return "" if name in ("", "none") else name


def _data_spec(value: Any, where: str) -> DataSpec:
    if isinstance(value, str):
        return DataSpec(kind="path", path=value) if "/" in value else DataSpec(kind=value)
    if not isinstance(value, Mapping):
        raise ConfigError(f"`{where}` must be a data kind, a dataset path or a table")
    allowed = set(DataSpec.__dataclass_fields__)
    unknown = sorted(set(value) - allowed)
    if unknown:
        raise ConfigError(f"unknown keys {unknown} in `{where}`; valid: {sorted(allowed)}")
    kwargs: dict[str, Any] = {k: tuple(v) if k == "hooks" else v for k, v in value.items()}
    return DataSpec(**kwargs)


def _variant(name: str, table: Any) -> Variant:
    if not isinstance(table, Mapping) or "policy" not in table:
        raise ConfigError(f"variant {name!r} must be a table with a `policy`")
    allowed = set(Variant.__dataclass_fields__) - {"name"}
    unknown = sorted(set(table) - allowed)
    if unknown:
        raise ConfigError(f"unknown keys {unknown} in variant {name!r}; valid: {sorted(allowed)}")
    kwargs = dict(table)
    if "data" in kwargs:
        kwargs["data"] = _data_spec(kwargs["data"], f"variants.{name}.data")
    return Variant(name=name, **kwargs)


def spec_from_mapping(doc: Mapping[str, Any]) -> tuple[SweepSpec, RunOptions]:
    """A :class:`SweepSpec` and :class:`RunOptions` from a TOML-shaped mapping."""
    unknown = sorted(set(doc) - set(SPEC_KEYS) - set(RUN_KEYS) - {"variants"})
    if unknown:
        raise ConfigError(f"unknown sweep keys {unknown}; valid: "
                          f"{sorted([*SPEC_KEYS, *RUN_KEYS, 'variants'])}")
    kwargs: dict[str, Any] = {}
    for key in SPEC_KEYS:
        if key not in doc:
            continue
        value = doc[key]
        if key in ("policies", "tasks", "modes", "context_lengths", "train_seeds"):
            value = tuple([value] if isinstance(value, str | int) else value)
        elif key == "perturbations":
            value = tuple(_perturbation(v) for v in ([value] if isinstance(value, str)
                                                     else value))
        elif key == "data":
            value = _data_spec(value, "data")
        kwargs[key] = value
    variants = doc.get("variants", {})
    if not isinstance(variants, Mapping):
        raise ConfigError("`variants` must be a table of tables")
    kwargs["variants"] = {name: _variant(name, t) for name, t in variants.items()}
    run = RunOptions(**{k: doc[k] for k in RUN_KEYS if k in doc})
    return SweepSpec(**kwargs), run


def load_config(path: str | os.PathLike[str]) -> dict[str, Any]:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"sweep config {p} does not exist")
    try:
        return tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{p} is not valid TOML: {err}") from err


# ------------------------------------------------------------ code version
@cache
def code_version() -> str:
    """ltbench's version and a hash of the source that can change a checkpoint
    (every ``.py`` file of :data:`TRAINING_CODE`, by its path inside its
    package's folder: :func:`ltbench.core.source.source_files`) and of the
    :data:`LIBRARIES`' versions."""
    import importlib.metadata

    import ltbench
    from ltbench.core.source import source_hash

    h = hashlib.sha256(source_hash(("ltbench", *TRAINING_CODE), top_only=("ltbench",)).encode())
    for lib in LIBRARIES:
        try:
            h.update(f"{lib}=={importlib.metadata.version(lib)}\0".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{lib} missing\0".encode())
    return f"{ltbench.__version__}+{h.hexdigest()[:12]}"


@cache
def plan_code_version() -> str:
    """A hash of the source that decides an expert-prefix plan: the envs
    (their experts), the decision finding and the plan itself."""
    from ltbench.core.source import source_hash

    return source_hash(("ltbench.envs", "ltbench.evaluation"),
                       names={"ltbench.evaluation": ("aliasing.py", "decisions.py",
                                                     "takeover.py")})[:12]


@cache
def train_policy_options() -> frozenset[str]:
    """Which of :data:`TRAINING_OPTIONS` ``train_policy`` takes in this version."""
    from ltbench.learning.pipeline import train_policy

    return frozenset(TRAINING_OPTIONS) & frozenset(inspect.signature(train_policy).parameters)


def probe_available(entry: str = PROBE_ENTRY) -> bool:
    module = entry.partition(":")[0]
    try:
        return importlib.util.find_spec(module) is not None
    except (ImportError, ValueError):
        return False


# ---------------------------------------------------------------- workers
@dataclass(frozen=True)
class Job:
    """What one worker does: train (or reuse) one checkpoint, evaluate its cells."""

    cells: tuple[Cell, ...]
    todo: tuple[tuple[int, ...], ...]
    """Per cell, the evaluation seeds still to play."""
    cache: str
    probe: bool = False
    probe_episodes: int | None = None
    takeovers: tuple[tuple[Any, ...] | None, ...] = ()
    """Per prefix cell, the takeovers (:class:`ltbench.evaluation.takeover.Takeover`) still
    to play, one per ``todo`` entry; ``None`` for a cell of full episodes."""

    @property
    def training(self) -> Training | None:
        return self.cells[0].training

    @property
    def episodes(self) -> int:
        return sum(map(len, self.todo))

    def cell_takeovers(self, index: int) -> tuple[Any, ...] | None:
        return self.takeovers[index] if self.takeovers else None


@dataclass
class Outcome:
    """What a job sends back: its cell records, probe results and, where the
    worker could not write them itself (Ray), its rows."""

    records: list[dict[str, Any]] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    probes: dict[str, Any] = field(default_factory=dict)


class Sink:
    """Where a job's output goes: the sweep folder itself (``out``), or memory;
    with ``rows`` (a Ray queue the driver drains), each row goes there as its
    episode ends, so that a worker killed mid-job loses none it had played."""

    def __init__(self, out: str | None, rows: Any = None) -> None:
        self.out = None if out is None else Path(out)
        self.rows = rows
        self.outcome = Outcome()

    def row(self, row: dict[str, Any]) -> None:
        if self.out is not None:
            append_rows(self.out / "results.csv", [row])
        elif self.rows is not None:
            self.rows.put(row)
        else:
            self.outcome.rows.append(row)

    def record(self, record: dict[str, Any]) -> None:
        self.outcome.records.append(record)  # small; the driver reads the failures
        if self.out is not None:
            append_jsonl(self.out / "cells.jsonl", [record])

    def probe(self, name: str, doc: Any) -> str:
        if self.out is None:
            self.outcome.probes[name] = doc
        else:
            write_probe(self.out, name, doc)
        return f"probes/{name}.json"


def append_jsonl(path: Path, records: Iterable[Mapping[str, Any]]) -> None:
    """Append JSON lines atomically (``O_APPEND`` under ``flock``, then fsync)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    text = "".join(json.dumps(r, sort_keys=True, default=str) + "\n" for r in records)
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        os.write(fd, text.encode())
        os.fsync(fd)
    finally:
        os.close(fd)


def write_probe(out: Path, name: str, doc: Any) -> None:
    folder = out / "probes"
    folder.mkdir(parents=True, exist_ok=True)
    tmp = folder / f".{name}.{os.getpid()}.tmp"
    tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
    os.replace(tmp, folder / f"{name}.json")


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    """An exclusive ``flock`` on ``path`` (released if the holder dies)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def worker_identity(backend: str) -> dict[str, Any]:
    """The process running a job: backend, pid, host, and Ray's view of it."""
    ident: dict[str, Any] = {"backend": backend, "pid": os.getpid(),
                             "hostname": platform.node()}
    if backend == "ray":
        import ray

        ctx = ray.get_runtime_context()
        ident.update(ray_worker_id=ctx.get_worker_id(), ray_node_id=ctx.get_node_id(),
                     ray_worker_process=ctx.worker.mode == ray.WORKER_MODE)
    return ident


def run_job(job: Job, out: str | None, backend: str = "local", rows: Any = None) -> Outcome:
    """Train (or reuse) the job's checkpoint, probe it, play its missing episodes.

    ``out`` is the sweep folder to write into, or ``None`` to send everything
    back in the :class:`Outcome` (each row through ``rows`` where given,
    :class:`Sink`). A failure is recorded for each of the job's cells, never
    raised."""
    import torch

    torch.set_num_threads(1)
    os.environ["LTBENCH_CACHE"] = job.cache
    sink = Sink(out, rows)
    ident = worker_identity(backend)
    started, cpu = time.time(), cpu_seconds()
    checkpoint: Path | None = None
    trained = False
    probe: str | None = None
    try:
        if job.training is not None:
            root = Path(job.cache) / "checkpoints"
            if not (root / job.training.dirname / MARKER).exists():
                # the demonstrations first, so that their cost is counted apart:
                # every cell of the task and training seed shares them
                ensure_data(job.training, root.parent / "datasets")
                ident["data_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
            checkpoint, trained = ensure_trained(job.training, root)
    except Exception as err:  # recorded; the sweep goes on
        for cell in job.cells:
            sink.record(_record(cell, ident, started, [], checkpoint, trained, None, err))
        return sink.outcome
    ident["train_s"] = round(time.time() - started, 3)
    ident["train_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
    if job.probe and job.training is not None and checkpoint is not None:
        t0 = time.time()
        try:
            doc = run_probe(job.cells[0], checkpoint, job.training, job.probe_episodes)
        except Exception as err:  # a failed probe is recorded; evaluation goes on
            doc = {"error": f"{type(err).__name__}: {err}"}
        probe = sink.probe(job.training.dirname, doc)
        ident["probe_s"] = round(time.time() - t0, 3)
        ident["probe_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
    for k, (cell, todo) in enumerate(zip(job.cells, job.todo, strict=True)):
        t0, played = time.time(), []
        error: BaseException | None = None
        try:
            for row in evaluate(cell, checkpoint, todo, job.cell_takeovers(k)):
                sink.row(row)
                played.append(row["eval_seed"])
        except Exception as err:  # recorded; the sweep goes on
            error = err
        ident["eval_cpu_s"], cpu = round(cpu_seconds() - cpu, 3), cpu_seconds()
        sink.record(_record(cell, ident, t0, played, checkpoint, trained, probe, error))
        trained = False  # the job's first record carries the training (and probe) time
        ident = {**ident, "train_s": 0.0, "probe_s": 0.0, "train_cpu_s": 0.0,
                 "probe_cpu_s": 0.0, "data_cpu_s": 0.0}
    return sink.outcome


def cpu_seconds() -> float:
    """CPU time (user and system) of this process and its finished children:
    what a cell costs on a shared machine, where wall time says little."""
    own, children = (resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                          resource.RUSAGE_CHILDREN))
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _record(cell: Cell, ident: Mapping[str, Any], started: float, played: list[int],
            checkpoint: Path | None, trained: bool, probe: str | None,
            error: BaseException | None) -> dict[str, Any]:
    return {
        "cell": cell.cell_id, **cell.row_identity(0), "eval_seed": None,
        "preset": cell.preset, "control_hz": cell.control_hz,
        "eval_seeds": played, "status": "error" if error else "ok",
        "error": None if error is None else f"{type(error).__name__}: {error}",
        "training_key": None if cell.training is None else cell.training.key(),
        "checkpoint": None if checkpoint is None else str(checkpoint),
        "trained": trained, "probe": probe, "eval_s": round(time.time() - started, 3),
        "finished": time.strftime("%Y-%m-%dT%H:%M:%S"), **ident,
    }


def _runs(seeds: Sequence[int]) -> Iterator[tuple[int, int]]:
    """Contiguous runs of sorted seeds as ``(first, count)``."""
    ordered = sorted(seeds)
    i = 0
    while i < len(ordered):
        j = i
        while j + 1 < len(ordered) and ordered[j + 1] == ordered[j] + 1:
            j += 1
        yield ordered[i], j - i + 1
        i = j + 1


def evaluate(cell: Cell, checkpoint: Path | None, seeds: Sequence[int],
             takeovers: Sequence[Any] | None = None) -> Iterator[dict[str, Any]]:
    """One results row per episode of ``cell`` on ``seeds``, as each finishes
    (with ``takeovers``, one per expert-prefix takeover instead).

    Episode ``s`` depends on its seed alone (the environment and the policy
    are reseeded at every reset), so playing a subset after a kill gives the
    rows an uninterrupted run would have."""
    from ltbench.core.results import provenance
    from ltbench.evaluation.rollout import episode_row, run_episodes
    from ltbench.evaluation.vector import run_prefix_episodes

    kwargs: dict[str, Any] = dict(cell.eval_options)
    if checkpoint is not None:
        kwargs["checkpoint"] = str(checkpoint)
    if takeovers is not None:
        for r in run_prefix_episodes(cell.task, cell.policy, list(takeovers),
                                     num_envs=PREFIX_ENVS, mode=cell.mode,
                                     obs_mode=cell.obs_mode,
                                     perturb=cell.perturbation or None,
                                     env_kwargs={"control_hz": cell.control_hz},
                                     policy_kwargs=kwargs):
            row = episode_row(r, cell.perturbation, context_length=cell.context_length,
                              train_seed=cell.train_seed, preset=cell.preset,
                              train_steps=cell.setting["train_steps"])
            yield {**provenance(), **row, "policy": cell.label}
        return
    for first, count in _runs(seeds):
        for r in run_episodes(cell.task, cell.policy, seed=first, episodes=count,
                              mode=cell.mode, obs_mode=cell.obs_mode,
                              perturb=cell.perturbation or None,
                              env_kwargs={"control_hz": cell.control_hz},
                              policy_kwargs=kwargs, split=cell.split):
            row = episode_row(r, cell.perturbation, context_length=cell.context_length,
                              train_seed=cell.train_seed, preset=cell.preset,
                              train_steps=cell.setting["train_steps"])
            yield {**provenance(), **row, "policy": cell.label}


def ensure_trained(training: Training, root: Path) -> tuple[Path, bool]:
    """The checkpoint of ``training``: from the cache, else trained into it.
    Returns the folder and whether it was trained now."""
    from ltbench.learning.pipeline import train_policy

    folder = root / training.dirname
    if (folder / MARKER).exists():
        return folder, False
    with _locked(root / f".{training.dirname}.lock"):
        if (folder / MARKER).exists():  # trained by another process meanwhile
            return folder, False
        init = None if training.init is None else ensure_trained(training.init, root)[0]
        data = ensure_data(training, root.parent / "datasets")
        shutil.rmtree(folder, ignore_errors=True)
        opts: dict[str, Any] = {k: dict(v) for k, v in training.options}
        t0 = time.perf_counter()
        _, losses = train_policy(
            training.policy, training.task, context_length=training.context_length,
            preset_name=training.preset, obs_mode=training.obs_mode, data=str(data),
            init=None if init is None else str(init), seed=training.train_seed,
            out=str(folder), steps=training.steps, progress=False, **opts)
        doc = {"key": training.key(), "identity": training.identity(), "steps": len(losses),
               "loss_first": losses[0] if losses else None,
               "loss_last": losses[-1] if losses else None,
               "wall_s": round(time.perf_counter() - t0, 3)}
        tmp = folder / f".{MARKER}.tmp"
        tmp.write_text(json.dumps(doc, indent=1, sort_keys=True, default=str))
        os.replace(tmp, folder / MARKER)
    return folder, True


def ensure_data(training: Training, root: Path) -> Path:
    """The training data of ``training``, collected once and cached (each
    dataset under its own lock)."""
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import DATA_OBS_MODE, PLANS, data_version, demonstrations

    spec, p = training.data, preset(training.preset)
    if spec.kind == "path":
        assert spec.path is not None
        return Path(spec.path)
    driver = None
    if training.driver is not None:  # the DAgger pool's driving checkpoint
        driver = ensure_trained(training.driver, root.parent / "checkpoints")[0]
    plan = PLANS[p.name]
    obs = DATA_OBS_MODE if training.obs_mode in ("state", "privileged") else training.obs_mode
    seed = training.train_seed
    short = training.task.removeprefix("ltbench/")
    n = spec.episodes or plan.episodes
    if spec.kind == "one_shot":
        return _collect(root / f"{p.name}-seed{seed}-oneshot-n{n}-{data_version()}",
                        training.task, n, seed, 0.0, obs, p.control_hz, mode="one_shot")
    if spec.kind in ("expert", "dagger") and spec.episodes is None:  # the preset's own
        with _locked(root / f".{short}-{p.name}-seed{seed}-demonstrations.lock"):
            expert = demonstrations(training.task, p, seed, training.obs_mode, root=root)
    else:
        expert = _collect(root / f"{p.name}-seed{seed}-noise{plan.noise}-n{n}-{data_version()}",
                          training.task, n, seed, plan.noise, obs, p.control_hz)
    if spec.kind == "expert":
        return expert
    if spec.kind == "dagger":
        assert driver is not None
        return _dagger_pool(root, training, driver, expert, n, spec.rollouts or n, obs)
    return _perturbation_pool(root, training, spec, expert, n, obs)


def _collect(out: Path, task: str, episodes: int, seed: int, noise: float, obs_mode: str,
             control_hz: int, **kwargs: Any) -> Path:
    """One collection into ``out``, under a lock of its own: two cells that
    need the same dataset collect it once, and cells that need different
    datasets of the same task never wait for each other."""
    from ltbench.data.collect import CollectConfig, collect

    with _locked(out.parent / f".{task.removeprefix('ltbench/')}-{out.name}.lock"):
        report = collect(CollectConfig(task=task, episodes=episodes, out=str(out), seed=seed,
                                       noise=noise, obs_mode=obs_mode, control_hz=control_hz,
                                       **kwargs))
    return Path(report.path)


def _merged(pool_root: Path, task: str, parts: Callable[[], list[Path]], name: str) -> Path:
    """The pool under ``pool_root``: found, else merged from ``parts()`` (under a lock)."""
    from ltbench.data.merge import merge_datasets

    with _locked(pool_root.parent / f".{task.removeprefix('ltbench/')}-{pool_root.name}.lock"):
        existing = sorted(pool_root.glob(f"ltbench/*/{name}-*"))
        if existing:
            return existing[0]
        return merge_datasets(parts(), pool_root, name=name)


def _perturbation_pool(root: Path, training: Training, spec: DataSpec, expert: Path, n: int,
                       obs_mode: str) -> Path:
    """The expert episodes pooled with perturbed ones (each hook on its own
    seeds, ``spec.perturbed`` episodes in all, a quarter of ``n`` by default)."""
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import PLANS, data_version

    p = preset(training.preset)
    noise, seed = PLANS[p.name].noise, training.train_seed
    total = spec.perturbed or max(2, n // 4)
    name = (f"{p.name}-seed{seed}-noise{noise}-n{n}-perturbed{total}-"
            f"{'+'.join(spec.hooks)}-{data_version()}")
    def parts() -> list[Path]:
        out = [expert]
        for i, hook in enumerate(spec.hooks):
            count = max(2, total // len(spec.hooks))
            start = seed + 100_000 * (i + 1)  # collection seeds apart from the expert's
            out.append(_collect(root / f"{name}-{hook}", training.task, count, start, noise,
                                obs_mode, p.control_hz, perturb=hook))
        return out

    return _merged(root / name, training.task, parts, "perturbation-pool")


def _dagger_pool(root: Path, training: Training, checkpoint: Path, expert: Path, demos: int,
                 rollouts: int, obs_mode: str) -> Path:
    """The expert demonstrations pooled with ``rollouts`` DAgger episodes of
    ``training.driver``'s ``checkpoint`` (seeds 500,000 above the demonstrations')."""
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import data_version

    driver = training.driver
    assert driver is not None
    p = preset(training.preset)
    name = f"dagger-{driver.dirname}-n{rollouts}-{data_version()}"

    def parts() -> list[Path]:
        return [expert, _collect(root / name, training.task, rollouts,
                                 training.train_seed + 500_000, 0.0, obs_mode, p.control_hz,
                                 kind="dagger", policy=driver.policy,
                                 checkpoint=str(checkpoint))]

    return _merged(root / f"{name}-pool-expert{demos}", training.task, parts, "dagger-pool")


def run_probe(cell: Cell, checkpoint: Path, training: Training, episodes: int | None = None,
              entry: str = PROBE_ENTRY) -> Any:
    """Call the probe entry with the keyword arguments it declares (the seam
    the memory probe plugs into; see the module docstring) and return its
    result as JSON-ready data: a mapping as it is, else its ``document``."""
    from ltbench.core.registry import load_attr

    fn = load_attr(entry)
    offered: dict[str, Any] = {
        "task": cell.task, "checkpoint": str(checkpoint), "mode": cell.mode,
        "obs_mode": cell.obs_mode, "control_hz": cell.control_hz, "preset": cell.preset,
        "context_length": cell.context_length, "seed": cell.eval_seeds[0],
        "train_seed": training.train_seed, "episodes": episodes}
    params = inspect.signature(fn).parameters
    takes_all = any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values())
    result = fn(**{k: v for k, v in offered.items()
                   if (takes_all or k in params) and v is not None})
    if isinstance(result, Mapping):
        return dict(result)
    document = getattr(result, "document", None)
    return dict(document) if isinstance(document, Mapping) else {"result": repr(result)}


# ---------------------------------------------------- worker process setup
def _init_local_worker(parent: int) -> None:
    die_with_parent(parent)
    import torch

    torch.set_num_threads(1)


def _ray_job(job: Job, rows: Any) -> Outcome:
    """The Ray task: the job, run in a Ray worker; each row is put on the
    driver's queue ``rows`` as its episode ends, the rest sent back."""
    return run_job(job, None, backend="ray", rows=rows)


# ------------------------------------------------------------------ driver
@dataclass(frozen=True)
class SweepResult:
    out: Path
    results: Path
    cells: int
    skipped: int
    episodes: int
    failed: list[str]
    wall_s: float

    def as_dict(self) -> dict[str, Any]:
        return {**asdict(self), "out": str(self.out), "results": str(self.results)}


def plan_jobs(cells: Sequence[Cell], done: set[tuple[str, ...]], cache: Path,
              probe: bool = False, probe_episodes: int | None = None,
              out: Path | None = None,
              plans: Mapping[str, Sequence[Any]] | None = None) -> list[Job]:
    """Group the unfinished cells by the checkpoint they need (one job each;
    untrained cells one job apiece), each with its missing seeds (a prefix
    cell: its missing takeovers of ``plans``, by cell id), the costliest
    first; probe the checkpoints that ``out`` holds no probe file of."""
    groups: dict[str, list[tuple[Cell, tuple[int, ...], tuple[Any, ...] | None]]] = {}
    for cell in cells:
        takeovers: tuple[Any, ...] | None = None
        if cell.prefix is not None:
            takeovers = tuple(
                t for t in (plans or {}).get(cell.cell_id, ())
                if resume_key(cell.row_identity(t.seed, t.stage_name)) not in done)
            todo = tuple(t.seed for t in takeovers)
        else:
            todo = tuple(s for s in cell.eval_seeds
                         if resume_key(cell.row_identity(s)) not in done)
        if not todo:
            continue
        key = cell.cell_id if cell.training is None else cell.training.key()
        groups.setdefault(key, []).append((cell, todo, takeovers))
    jobs = []
    for g in groups.values():
        training = g[0][0].training
        probed = training is None or (out is not None and
                                      (out / "probes" / f"{training.dirname}.json").exists())
        prefixed = any(t is not None for _, _, t in g)
        jobs.append(Job(cells=tuple(c for c, _, _ in g), todo=tuple(t for _, t, _ in g),
                        cache=str(cache), probe=probe and not probed,
                        probe_episodes=probe_episodes,
                        takeovers=tuple(t for _, _, t in g) if prefixed else ()))
    return sorted(jobs, key=_cost, reverse=True)


def takeover_plans(cells: Sequence[Cell], root: Path, workers: int = 1,
                   log: Callable[[str], None] | None = None) -> dict[str, list[Any]]:
    """The expert-prefix takeovers of each prefix cell, by cell id: one plan
    per task, mode, split, rule and evaluation seeds, shared by every cell
    that asks for it and cached under ``root/plans`` (keyed by those and the
    code of the envs and of the plan), so no rerun records its expert
    episodes again."""
    from ltbench.evaluation.takeover import prefix_plan

    out: dict[str, list[Any]] = {}
    for cell in cells:
        if cell.prefix is None:
            continue
        plan = _cached_plan(cell, root)
        if plan is None:
            if log is not None:
                log(f"sweep: recording the expert's episodes of {cell.task} ({cell.mode}) "
                    f"for the takeover plan ({len(cell.eval_seeds)} seeds)")
            t0 = cpu_seconds()
            plan = prefix_plan(cell.task, cell.eval_seeds, control_hz=cell.control_hz,
                               mode=cell.mode, which=cell.prefix, split=cell.split,
                               workers=workers)
            path = _plan_path(cell, root)
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(f".{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"cpu_s": round(cpu_seconds() - t0, 3),
                                       "takeovers": [asdict(t) for t in plan]}, indent=1))
            os.replace(tmp, path)
        out[cell.cell_id] = plan
    return out


def _cost(job: Job) -> tuple[int, int, int]:
    """Longest first (trained, then by context length, then by episodes), so
    that the pool's tail is short."""
    training = job.training
    return (training is not None, 0 if training is None else training.context_length,
            job.episodes)


class _Progress:
    """Bars over cells and episodes; episodes counted from rows as they land."""

    def __init__(self, cells: int, episodes: int, results: Path, enabled: bool) -> None:
        from tqdm import tqdm

        self.cells = tqdm(total=cells, desc="cells", unit="cell", file=sys.stderr,
                          disable=not enabled, position=0)
        self.episodes = tqdm(total=episodes, desc="episodes", unit="ep", file=sys.stderr,
                             disable=not enabled, position=1)
        self.results = results
        self.offset = results.stat().st_size if results.exists() else 0

    def poll(self) -> None:
        """Count the rows appended since the last poll (local workers write them)."""
        if not self.results.exists():
            return
        with self.results.open("rb") as f:
            f.seek(self.offset)
            chunk = f.read()
        self.offset += len(chunk)
        header = 1 if chunk.startswith(b"task,") else 0
        self.episodes.update(max(0, chunk.count(b"\n") - header))

    def close(self) -> None:
        self.poll()
        self.cells.close()
        self.episodes.close()


def _write_outcome(out: Path, outcome: Outcome) -> None:
    if outcome.rows:
        append_rows(out / "results.csv", outcome.rows)
    for name, doc in outcome.probes.items():
        write_probe(out, name, doc)
    if outcome.records:  # only a job that ran without the sweep folder sends rows back
        append_jsonl(out / "cells.jsonl", outcome.records)


def _failed(records: Iterable[Mapping[str, Any]]) -> list[str]:
    return [f"{r['cell']}: {r['error']}" for r in records if r.get("status") == "error"]


def _run_local(jobs: Sequence[Job], out: Path, workers: int, bars: _Progress) -> list[str]:
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    failed: list[str] = []
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=ctx,
                             initializer=_init_local_worker, initargs=(os.getpid(),)) as pool:
        pending = {pool.submit(run_job, job, str(out), "local"): job for job in jobs}
        while pending:
            done, _ = wait(list(pending), timeout=WATCH_S, return_when=FIRST_COMPLETED)
            bars.poll()
            for future in done:
                job = pending.pop(future)
                try:
                    failed += _failed(future.result().records)
                except Exception as err:  # the worker died: every cell of the job failed
                    failed += [f"{c.cell_id}: {type(err).__name__}: {err}" for c in job.cells]
                bars.cells.update(len(job.cells))
    return failed


def _run_ray(jobs: Sequence[Job], out: Path, workers: int, address: str | None,
             bars: _Progress) -> list[str]:
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    import ray

    own = not ray.is_initialized()
    if own and address:
        ray.init(address=address, log_to_driver=False)
    elif own:
        ray.init(num_cpus=workers, _node_ip_address="127.0.0.1", include_dashboard=False,
                 log_to_driver=False)
    from ray.util.queue import Queue

    failed: list[str] = []
    try:
        rows = Queue(actor_options={"num_cpus": 0})
        task = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
        pending = {task.remote(job, rows): job for job in jobs}
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1, timeout=WATCH_S)
            _drain(rows, out)  # the rows of the episodes played so far
            for ref in ready:
                job = pending.pop(ref)
                try:
                    outcome = ray.get(ref)
                except Exception as err:  # the task died: every cell of the job failed
                    failed += [f"{c.cell_id}: {type(err).__name__}: {err}" for c in job.cells]
                else:
                    _drain(rows, out)  # the job's last rows came before its return
                    _write_outcome(out, outcome)
                    failed += _failed(outcome.records)
                bars.cells.update(len(job.cells))
            bars.poll()
        _drain(rows, out)
    finally:
        if own:
            ray.shutdown()
    return failed


def _drain(rows: Any, out: Path) -> None:
    """Append the rows waiting on the Ray queue to the sweep's results."""
    waiting = rows.qsize()
    if waiting:
        append_rows(out / "results.csv", rows.get_nowait_batch(waiting))


CELL_FIELDS = ("policies", "tasks", "modes", "perturbations", "context_lengths",
               "train_seeds", "episodes", "probe", "variants")
"""Spec fields whose change adds (or leaves out) cells: a rerun into a sweep
folder may change them with ``add_cells``. Any other field (the preset,
training steps, data, seeds, split, takeover rule) changes what the rows
already there mean, and is refused whatever is asked."""
SPEC_FILE = "spec.json"


def check_folder_spec(folder: Path, spec: SweepSpec, add_cells: bool = False) -> None:
    """Refuse to run ``spec`` into a folder that holds another sweep's rows.

    The folder's first run wrote its spec to :data:`SPEC_FILE`. A spec that
    differs from it is refused (:class:`ConfigError`, naming the fields),
    unless ``add_cells`` and every differing field is in :data:`CELL_FIELDS`
    (a variant already in the folder must stay as it was)."""
    path = folder / SPEC_FILE
    if not path.exists():
        return
    old = json.loads(path.read_text())
    new = json.loads(json.dumps(spec.as_dict(), sort_keys=True, default=str))
    differ = sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))
    if add_cells:
        changed = [name for name, v in old.get("variants", {}).items()
                   if name in new.get("variants", {}) and new["variants"][name] != v]
        differ = [k for k in differ if k not in CELL_FIELDS] + [f"variants.{n}" for n in changed]
    if differ:
        shown = ", ".join(f"{k} ({old.get(k)!r} there, {new.get(k)!r} here)"
                          if not k.startswith("variants.") else k for k in differ)
        raise ConfigError(
            f"{folder} holds the rows of another sweep: {shown} differ; write to another "
            "folder" + ("" if add_cells else ", or add cells with --add-cells"))


def run_sweep(spec: SweepSpec, out: str | os.PathLike[str], *, backend: str = "local",
              workers: int = 2, address: str | None = None, cache: str | None = None,
              progress: bool = True, log: Callable[[str], None] | None = None,
              add_cells: bool = False, check_spec: bool = True) -> SweepResult:
    """Run every unfinished cell of ``spec``; rows go to ``out/results.csv``.

    A folder that holds another sweep's rows is refused
    (:func:`check_folder_spec`; ``check_spec=False`` for a caller that
    checks the folder itself, as ``ltbench reproduce`` does per experiment)."""
    from ltbench.learning.pipeline import cache_root

    RunOptions(str(out), backend, address, workers)  # checks them
    t0 = time.perf_counter()
    folder = Path(out)
    if check_spec:
        check_folder_spec(folder, spec, add_cells)
    folder.mkdir(parents=True, exist_ok=True)
    if check_spec and not (folder / SPEC_FILE).exists():
        (folder / SPEC_FILE).write_text(json.dumps(spec.as_dict(), indent=1, sort_keys=True,
                                                   default=str))
    results = folder / "results.csv"
    cells = spec.cells()
    done = {resume_key(r) for r in read_rows(results)}
    root = Path(cache).resolve() if cache else cache_root().resolve()
    plans = takeover_plans(cells, root, workers, log)
    jobs = plan_jobs(cells, done, root, spec.probe, spec.probe_episodes, folder, plans)
    append_jsonl(folder / "sweeps.jsonl", [{
        "started": time.strftime("%Y-%m-%dT%H:%M:%S"), "backend": backend, "workers": workers,
        "code_version": code_version(), "spec": spec.as_dict(),
        "cells": [c.cell_id for c in cells]}])
    todo_cells = sum(len(j.cells) for j in jobs)
    episodes = sum(j.episodes for j in jobs)
    if log is not None:
        log(f"sweep: {len(cells)} cells, {len(cells) - todo_cells} already complete; "
            f"{episodes} episodes to play in {len(jobs)} jobs on the {backend} backend")
    bars = _Progress(todo_cells, episodes, results, progress)
    try:
        if not jobs:
            failed: list[str] = []
        elif backend == "ray":
            failed = _run_ray(jobs, folder, workers, address, bars)
        else:
            failed = _run_local(jobs, folder, workers, bars)
    finally:
        bars.close()
    return SweepResult(folder, results, len(cells), len(cells) - todo_cells, episodes, failed,
                       time.perf_counter() - t0)


# ----------------------------------------------------------------- dry run
COST_FIELDS = ("data_cpu_s", "train_cpu_s", "probe_cpu_s", "eval_cpu_s")


def cost_key(record: Mapping[str, Any]) -> tuple[str, ...]:
    """What a measured cost is looked up by: preset, task, mode, policy label,
    context length and whether the cell played takeovers."""
    cell = str(record.get("cell", ""))
    return (str(record.get("preset", "")), str(record.get("task", "")),
            str(record.get("mode", "")), str(record.get("policy", "")),
            str(record.get("context_length", "")), str("|prefix:" in cell))


def measured_costs(paths: Iterable[Path]) -> dict[tuple[str, ...], dict[str, float]]:
    """Mean measured CPU seconds per cost key from ``cells.jsonl`` files:
    ``data`` and ``train`` (of the records that trained), ``probe`` (that
    probed) and ``eval`` per evaluation seed played."""
    sums: dict[tuple[str, ...], dict[str, list[float]]] = {}
    for path in paths:
        if not path.exists():
            continue
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue  # a torn last line
            if r.get("status") != "ok" or "eval_cpu_s" not in r:
                continue
            d = sums.setdefault(cost_key(r), {k: [] for k in ("data", "train", "probe", "eval")})
            if r.get("trained"):
                d["train"].append(float(r.get("train_cpu_s", 0.0)))
                d["data"].append(float(r.get("data_cpu_s", 0.0)))
            if r.get("probe_cpu_s"):
                d["probe"].append(float(r["probe_cpu_s"]))
            seeds = len(set(r.get("eval_seeds") or []))
            if seeds:
                d["eval"].append(float(r["eval_cpu_s"]) / seeds)
    return {k: {f: sum(v) / len(v) for f, v in d.items() if v} for k, d in sums.items()}


def dry_run(spec: SweepSpec, out: str | os.PathLike[str], cache: str | None = None,
            costs: Sequence[str | os.PathLike[str]] = ()) -> dict[str, Any]:
    """What :func:`run_sweep` would play, and its predicted CPU minutes.

    Each cell: whether its checkpoint is cached, how many evaluation seeds
    are still to play (a prefix cell: the seeds of its takeovers not yet in
    the results; while its plan is not recorded, its seeds without a takeover
    row), and its cost
    from the measured costs of the same preset, task, mode, policy and
    context length (``cells.jsonl`` of ``out`` and of each of ``costs``, a
    file or a folder searched for them): training (and its demonstrations)
    unless cached, the probe unless done, and evaluation per seed.
    Nothing is trained, recorded or written."""
    from ltbench.learning.pipeline import cache_root

    folder = Path(out)
    check_folder_spec(folder, spec, add_cells=True)
    root = Path(cache).resolve() if cache else cache_root().resolve()
    files = [folder / "cells.jsonl"]
    for c in map(Path, costs):
        files += sorted(c.rglob("cells.jsonl")) if c.is_dir() else [c]
    files = list(dict.fromkeys(f.resolve() for f in files))  # each file once
    measured = measured_costs(files)
    rows_there = read_rows(folder / "results.csv")
    done = {resume_key(r) for r in rows_there}
    # without its plan, a prefix cell's seed counts as played when it has any takeover row
    taken = {resume_key({**r, "takeover_stage": "", "prefix": ""}) for r in rows_there
             if r["prefix"]}
    rows, seen_training, seen_data = [], set(), set()
    for cell in spec.cells():
        if cell.prefix is not None:
            plan = _cached_plan(cell, root)
            todo = (sorted({t.seed for t in plan if resume_key(cell.row_identity(
                t.seed, t.stage_name)) not in done}) if plan is not None
                    else [s for s in cell.eval_seeds
                          if resume_key(cell.row_identity(s)) not in taken])
        else:
            plan = None
            todo = [s for s in cell.eval_seeds if resume_key(cell.row_identity(s)) not in done]
        key = cost_key({"preset": cell.preset, "task": cell.task, "mode": cell.mode,
                        "policy": cell.label, "context_length": cell.context_length,
                        "cell": cell.cell_id})
        cost = measured.get(key)
        training = cell.training
        cached = training is not None and (root / "checkpoints" / training.dirname /
                                           MARKER).exists()
        probed = training is None or not spec.probe or (
            folder / "probes" / f"{training.dirname}.json").exists()
        # a cell with nothing to play gets no job: neither trained nor probed
        first = bool(todo) and training is not None and training.key() not in seen_training
        train = first and not cached
        probe = first and not probed
        minutes: float | None = None
        if not (todo or train or probe):
            minutes = 0.0
        elif cost is not None:
            seconds = cost.get("eval", 0.0) * len(todo)
            if train:
                assert training is not None
                seconds += cost.get("train", 0.0)
                data_key = (training.task, training.train_seed, json.dumps(
                    training.data.identity(), sort_keys=True, default=str))
                if data_key not in seen_data:  # shared by the task's trainings
                    seconds += cost.get("data", 0.0)
                    seen_data.add(data_key)
            if probe:
                seconds += cost.get("probe", 0.0)
            minutes = seconds / 60
        if training is not None:
            seen_training.add(training.key())
        rows.append({"cell": cell.cell_id, "checkpoint_cached": cached,
                     "seeds_to_play": len(todo), "takeover_plan": None if plan is None
                     else len(plan), "predicted_cpu_minutes": minutes})
    known = [r["predicted_cpu_minutes"] for r in rows if r["predicted_cpu_minutes"] is not None]
    return {"cells": rows, "unmeasured": sum(r["predicted_cpu_minutes"] is None for r in rows),
            "predicted_cpu_minutes": sum(known), "cost_files": [str(f) for f in files
                                                                 if f.exists()]}


def render_dry_run(doc: Mapping[str, Any]) -> str:
    """The dry run as a table, one line per cell, and its total."""
    lines = [f"{'cell':<58} {'cached':>6} {'to play':>7} {'CPU min':>8}"]
    for r in doc["cells"]:
        m = r["predicted_cpu_minutes"]
        lines.append(f"{r['cell']:<58} {'yes' if r['checkpoint_cached'] else 'no':>6} "
                     f"{r['seeds_to_play']:>7} {'?' if m is None else f'{m:.1f}':>8}")
    total = f"predicted: {doc['predicted_cpu_minutes']:.1f} CPU minutes"
    if doc["unmeasured"]:
        total += (f", plus {doc['unmeasured']} cells without a measured cost of the same "
                  "preset, task, mode, policy and context length (?)")
    sources = ", ".join(doc["cost_files"]) or "none"
    return "\n".join([*lines, total, f"measured costs from: {sources}"])


def _plan_path(cell: Cell, root: Path) -> Path:
    ident = {"task": cell.task, "mode": cell.mode, "split": cell.split,
             "rule": cell.prefix, "control_hz": cell.control_hz,
             "seeds": list(cell.eval_seeds), "code": plan_code_version()}
    key = hashlib.sha256(json.dumps(ident, sort_keys=True).encode()).hexdigest()[:16]
    return root / "plans" / f"{key}.json"


def _cached_plan(cell: Cell, root: Path) -> list[Any] | None:
    from ltbench.evaluation.takeover import Takeover

    path = _plan_path(cell, root)
    if not path.exists():
        return None
    return [Takeover(**t) for t in json.loads(path.read_text())["takeovers"]]

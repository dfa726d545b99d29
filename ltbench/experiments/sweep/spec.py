"""A sweep's specification: its policies (each a registered policy or a
:class:`Variant` of one), tasks, modes, perturbations, context lengths and
training seeds, checked on construction (:class:`SweepSpec`) and expanded
into :class:`Cell` s, each with the :class:`Training` that decides its
checkpoint; read from a TOML-shaped mapping (:func:`spec_from_mapping`,
:func:`load_config`, the keys of :mod:`ltbench.experiments.sweep`)."""

from __future__ import annotations

import hashlib
import importlib.util
import inspect
import json
import os
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from functools import cache
from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.policy import FIXED_CONTEXT
from ltbench.core.results import KEY_COLUMNS, row_key
from ltbench.core.seeds import EVAL_SEED_START
from ltbench.experiments.sweep.versions import code_version

UNTRAINED = ("random", "expert")
PRIVILEGED = ("oracle_stage",)
"""Policies that read the privileged observation (the stage index)."""
BACKENDS = ("local", "ray")
DATA_KINDS = ("expert", "expert+perturbations", "one_shot", "path", "dagger")
DEFAULT_EPISODES = 20
DEFAULT_SPLIT = "test"
PROBE_ENTRY = "ltbench.evaluation.probe:run_probe"
TRAINING_OPTIONS = ("model", "policy_options", "train_options", "loader_options")
"""Variant fields passed to :func:`ltbench.learning.pipeline.train_policy` as keyword
arguments of the same name (only when not empty)."""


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

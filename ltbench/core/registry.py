"""Registries of tasks, policies and CLI commands, found through entry points.

Every entry is a lazy ``"module:attribute"`` string: nothing is imported until
it is used, and a third-party package registers its own task, policy or
command by declaring an entry point in one of the groups below. An unknown
name raises :class:`~ltbench.core.errors.UnknownNameError`, which lists the valid
names and suggests the closest one.
"""

from __future__ import annotations

import importlib
from functools import cache
from importlib.metadata import entry_points
from typing import Any

from ltbench.core.errors import UnknownNameError
from ltbench.core.types import TaskSpec

TASK_GROUP = "ltbench.tasks"
POLICY_GROUP = "ltbench.policies"
COMMAND_GROUP = "ltbench.commands"
NAMESPACE = "ltbench/"


def load_attr(path: str) -> Any:
    """Import ``"package.module:attr"`` and return the attribute."""
    module_name, _, attr = path.partition(":")
    module = importlib.import_module(module_name)
    return getattr(module, attr) if attr else module


@cache
def task_specs() -> dict[str, TaskSpec]:
    """Every registered task, by full id (``ltbench/Relay-v0``)."""
    specs: dict[str, TaskSpec] = {}
    for ep in entry_points(group=TASK_GROUP):
        loaded = ep.load()
        for spec in loaded if isinstance(loaded, list | tuple) else [loaded]:
            specs[spec.id] = spec
    return specs


def task_id(name: str) -> str:
    """The full id of a task given with or without the ``ltbench/`` prefix."""
    full = name if name.startswith(NAMESPACE) else NAMESPACE + name
    specs = task_specs()
    if full not in specs:  # suggest from the short names, which are what users type
        short = [s.removeprefix(NAMESPACE) for s in specs]
        raise UnknownNameError("task", name.removeprefix(NAMESPACE), short)
    return full


def task_spec(name: str) -> TaskSpec:
    return task_specs()[task_id(name)]


def register_gymnasium() -> None:
    """Register every task with gymnasium under the ``ltbench/`` namespace.

    With no ``max_episode_steps``: a task's time limit is in simulated
    seconds (``TaskSpec.episode_seconds``) and the env truncates itself at
    its control rate, so no ``TimeLimit`` wrapper counts steps of one rate
    (a ``max_episode_steps`` given to ``gym.make`` still adds one)."""
    import gymnasium as gym

    for spec in task_specs().values():
        if spec.id not in gym.registry:
            gym.register(id=spec.id, entry_point=spec.entry_point)


@cache
def policy_entry_points() -> dict[str, str]:
    """Every registered policy: name -> ``"module:factory"``."""
    return {ep.name: ep.value for ep in entry_points(group=POLICY_GROUP)}


def policy_factory(name: str) -> Any:
    eps = policy_entry_points()
    if name not in eps:
        raise UnknownNameError("policy", name, eps)
    return load_attr(eps[name])


def policy_hook(name: str, hook: str) -> Any:
    """An optional function a policy's plugin offers beside its factory (the
    factory's module attribute ``hook``), or ``None``: how the benchmarks ask a
    policy for its own fast-path figures without the core importing it."""
    eps = policy_entry_points()
    if name not in eps:
        raise UnknownNameError("policy", name, eps)
    return getattr(load_attr(eps[name].partition(":")[0]), hook, None)


@cache
def command_entry_points() -> dict[str, str]:
    """CLI subcommands contributed by other packages: name -> ``"module:register"``."""
    return {ep.name: ep.value for ep in entry_points(group=COMMAND_GROUP)}

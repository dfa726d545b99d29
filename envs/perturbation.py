"""Perturbations: a fixed, named set of hooks per task, fired by schedules.

A hook changes the scene (removes a part, pushes the gripper). A
:class:`PerturbationSchedule` says when it fires: a delay after a stage is
reached, at a given step, or at random with a per-step probability. Every
hook has a default schedule that fires a documented delay after the stage
that installs its part, so there is always something to remove. Each firing
is recorded with whether the task recovered from it (the paper's
perturbation metric): a hook that undid a stage is recovered when the score
climbs back to its value before the firing; one that undid nothing, when the
score rises above it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

from ltbench.core.errors import ConfigError, UnknownNameError


@dataclass(frozen=True)
class PerturbationSchedule:
    """When a hook fires. Exactly one of ``after_stage``, ``at_step`` or
    ``probability`` is set; ``delay_s`` applies to ``after_stage``."""

    hook: str
    after_stage: str | None = None
    delay_s: float = 0.0
    at_step: int | None = None
    probability: float | None = None
    once: bool = True

    def __post_init__(self) -> None:
        set_ = [x is not None for x in (self.after_stage, self.at_step, self.probability)]
        if sum(set_) != 1:
            raise ConfigError(
                f"schedule for {self.hook!r} needs exactly one of after_stage, at_step, "
                f"probability; got {self}"
            )
        if self.probability is not None and not 0 <= self.probability <= 1:
            raise ConfigError(f"probability must be in [0, 1], got {self.probability}")
        if self.delay_s < 0:
            raise ConfigError(f"delay_s must be >= 0, got {self.delay_s}")


@dataclass(frozen=True)
class Hook:
    """A named perturbation: ``apply(env)`` changes the scene and returns
    whether it undid a stage."""

    name: str
    apply: Callable[[Any], bool]
    default: PerturbationSchedule
    description: str


def resolve_schedules(
    requested: Sequence[str | PerturbationSchedule | Mapping[str, Any]] | None,
    hooks: Mapping[str, Hook],
) -> list[PerturbationSchedule]:
    """Turn hook names, mappings or schedules into validated schedules."""
    out = []
    for item in requested or []:
        if isinstance(item, str):
            if item not in hooks:
                raise UnknownNameError("perturbation hook", item, hooks)
            out.append(hooks[item].default)
            continue
        schedule = item if isinstance(item, PerturbationSchedule) else PerturbationSchedule(**item)
        if schedule.hook not in hooks:
            raise UnknownNameError("perturbation hook", schedule.hook, hooks)
        out.append(schedule)
    return out


@dataclass
class FiredRecord:
    hook: str
    step: int
    stage: str
    score_before: float
    undid_stage: bool
    recovered: bool = False
    recovered_step: int | None = None

    def update(self, score: float, step: int) -> None:
        if self.recovered:
            return
        if (score >= self.score_before - 1e-9) if self.undid_stage else (
            score > self.score_before + 1e-9
        ):
            self.recovered, self.recovered_step = True, step

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


class PerturbationRunner:
    """Fires an episode's schedules and keeps their records."""

    def __init__(self, schedules: Sequence[PerturbationSchedule], control_hz: float) -> None:
        self.schedules = list(schedules)
        self.control_hz = control_hz
        self.records: list[FiredRecord] = []
        self._fired: set[int] = set()
        self._stage_step: dict[str, int] = {}

    def due(self, step: int, stages_reached: Sequence[str], uniform: Callable[[], float]) -> list[
        PerturbationSchedule
    ]:
        for name in stages_reached:  # reached as the previous step ended
            self._stage_step.setdefault(name, step - 1)
        due = []
        for i, s in enumerate(self.schedules):
            if s.once and i in self._fired:
                continue
            if s.at_step is not None:
                fire = step == s.at_step
            elif s.after_stage is not None:
                t0 = self._stage_step.get(s.after_stage)
                fire = t0 is not None and step - t0 >= round(s.delay_s * self.control_hz)
                if fire and not s.once:
                    self._stage_step.pop(s.after_stage)
            else:
                fire = uniform() < (s.probability or 0.0)
            if fire:
                self._fired.add(i)
                due.append(s)
        return due

    def fired(self, schedule: PerturbationSchedule, step: int, stage: str, score: float,
              undid: bool) -> None:
        self.records.append(FiredRecord(schedule.hook, step, stage, score, undid))

    def update(self, score: float, step: int) -> None:
        for r in self.records:
            r.update(score, step)

    def with_stage_forgotten(self, stage: str) -> None:
        """A stage was undone: its schedule clock starts again when it is re-reached."""
        self._stage_step.pop(stage, None)


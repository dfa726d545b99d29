"""Rubric scorers: a total in [0, 1] and the named parts it is made of.

Rubrics read physics through the task's named accessors (never the expert's
state machine). A result's ``parts`` add up to its ``score``; a test checks it.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from functools import cached_property


@dataclass(frozen=True)
class RubricResult:
    """The rubric so far: its total, its named parts and the current stage."""

    score: float
    parts: dict[str, float]
    stage: int
    stage_name: str
    success: bool
    broken: str | None = None
    """The rule that was broken (the episode then ends), or ``None``."""

    @cached_property
    def _info(self) -> dict[str, object]:
        return {
            "score": self.score,
            "stage": self.stage,
            "stage_name": self.stage_name,
            "success": self.success,
            "broken": self.broken,
            **{f"rubric/{k}": v for k, v in self.parts.items()},
        }

    def info(self) -> dict[str, object]:
        """The result as ``info`` entries (a new dict each call)."""
        return dict(self._info)


@dataclass
class PrefixRubric:
    """Milestones scored as the longest in-order prefix reached.

    Each milestone has the cumulative value the paper gives it; the score is
    the value of the last milestone of the longest prefix of milestones that
    have all been reached, so a skipped milestone caps the score, and a later
    milestone reached before an earlier one adds nothing until the earlier
    one is reached. Each part is the increment its milestone adds.
    """

    milestones: Sequence[tuple[str, float]]
    reached: set[str] = field(default_factory=set)

    def __post_init__(self) -> None:
        values = [v for _, v in self.milestones]
        if values != sorted(values) or not 0 < values[-1] <= 1.0 + 1e-9:
            raise ValueError(f"milestone values must rise to at most 1.0, got {values}")

    @property
    def names(self) -> list[str]:
        return [name for name, _ in self.milestones]

    def reach(self, name: str) -> None:
        if name not in self.names:
            raise ValueError(f"unknown milestone {name!r}; valid: {self.names}")
        self.reached.add(name)

    def undo(self, name: str) -> None:
        """Forget a milestone (a perturbation removed what it installed)."""
        self.reached.discard(name)

    def prefix(self) -> int:
        """How many milestones, from the first, have all been reached."""
        n = 0
        for name in self.names:
            if name not in self.reached:
                break
            n += 1
        return n

    def result(self, stage_names: Sequence[str], broken: str | None = None) -> RubricResult:
        n = self.prefix()
        parts, prev = {}, 0.0
        for i, (name, value) in enumerate(self.milestones):
            parts[name] = (value - prev) if i < n else 0.0
            prev = value
        score = float(sum(parts.values()))
        success = n == len(self.milestones) and broken is None
        stage = min(n, len(stage_names) - 1)
        return RubricResult(score, parts, stage, stage_names[stage], success, broken)

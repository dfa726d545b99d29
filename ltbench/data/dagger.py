"""DAgger's intervention rule: when the scripted expert takes over from the
policy that drives a ``dagger`` collection (:mod:`ltbench.data.collect`,
``ltbench collect --dagger POLICY``), and when it hands back. Each step
of such an episode records whether its action was the robot's or the
correction (``is_correction``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ltbench.core.errors import ConfigError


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

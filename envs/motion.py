"""How the scripted experts move a mocap hand: one step along a braking curve.

Pup Go Car and Gear Bot share the motion; each task has its own speeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Speeds:
    """An expert's speeds (m/s) and accelerations (m/s^2)."""

    fast: float
    """The travelling speed."""
    start: float
    """The speed at which a motion from rest starts."""
    accel: float
    """How fast it speeds up at most."""
    decel: float
    """How fast it slows down and turns at most; it brakes on the curve
    ``sqrt(2 * decel * distance)``, so it arrives at a goal at rest."""


def braking_step(v: np.ndarray, delta: np.ndarray, end_speed: float, hz: float,
                 speeds: Speeds) -> np.ndarray:
    """This step's mocap displacement (m) towards a waypoint ``delta`` away,
    from the last step's displacement ``v``.

    The speed towards the waypoint follows the braking curve (``fast`` at
    most, ``end_speed`` at the waypoint, an exact landing on a final goal,
    ``end_speed`` 0); from ``v`` it grows by at most ``accel`` (a motion
    from rest starts at ``start``) and shrinks by ``decel``, and any sideways
    velocity dies out at ``decel``. So the speed never jumps: a slow approach
    is never followed at once by a fast departure."""
    acc, dec = speeds.accel / hz**2, speeds.decel / hz**2
    dist = float(np.linalg.norm(delta))
    if dist < 1e-9:
        along, unit = 0.0, np.zeros(3)
    else:
        unit = delta / dist
        along = float(v @ unit)
    side_v = v - along * unit
    side_speed = float(np.linalg.norm(side_v))
    if side_speed > 0:
        side_v *= max(0.0, side_speed - dec) / side_speed
    wanted = min(speeds.fast / hz, math.sqrt((end_speed / hz) ** 2 + 2 * dec * dist))
    if along < -acc:  # moving away: brake that first
        along = min(wanted, along + 2 * dec)
    elif wanted > along:
        along = min(wanted, max(along + acc, speeds.start / hz))
    else:
        along = max(wanted, along - 2 * dec)
    if along >= dist:  # land on the waypoint, never past it
        return delta + side_v
    return along * unit + side_v

"""How the scripted experts move the mocap hands.

:func:`braking_step` is one step along a braking curve; :class:`ScriptedArmsEnv`
turns a plan per arm (:class:`ArmPlan`: a goal, a grip, an orientation) into
the arm's action, routed up, across and down (:class:`Routing`). Pup Go Car
and Gear Bot share the motion, and the hands it moves (parked at cruise
height, a grasp weld to each graspable part); each task has its own speeds
and routing.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import ClassVar

import mujoco
import numpy as np
from dm_control import mjcf

from ltbench.core.types import ARM_NAMES
from ltbench.envs.base import MAX_ANG_SPEED, MAX_SPEED, LtbenchEnv, grasp_weld
from ltbench.envs.mechanics import add_weld
from ltbench.envs.scene import (
    GripperModel,
    add_grippers,
    build_arena,
    compile_model,
    quat_angle,
    quat_mul,
)

ANGLE_READY = math.radians(2.0)
"""A hand this close to its target orientation counts as turned."""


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


@dataclass(frozen=True)
class Routing:
    """How an expert routes a hand to a goal: up to ``cruise`` (palm height,
    m), across, then straight down. It descends once within ``xy_ready`` (m)
    of the goal's column; below cruise height a goal within ``xy_correct``
    is approached directly; corners are taken at ``corner_speed`` (m/s)."""

    cruise: float
    xy_ready: float
    xy_correct: float
    corner_speed: float


@dataclass
class ArmPlan:
    """What the expert wants of one arm this step."""

    goal: np.ndarray
    grip: float = -1.0
    trigger: bool = False
    quat: np.ndarray | None = None
    """Target orientation (the task's ``nominal_quat`` when ``None``)."""
    turn: np.ndarray | None = None
    """An explicit angular action (roll, pitch, yaw), overriding ``quat``."""
    route: bool = True
    """Up to cruise height, across, then straight down (else straight to the goal)."""
    cruise: float | None = None
    """The cruise height of this motion (the task's :class:`Routing` when ``None``)."""


class ScriptedArmsEnv(LtbenchEnv):
    """An env whose scripted expert turns one :class:`ArmPlan` per arm into
    its 8 action components (Pup Go Car, Gear Bot).

    A task sets :attr:`speeds`, :attr:`routing` and :attr:`turn_limit`, and
    says when a hand may leave its route (:meth:`route_ready`); the arms'
    velocities are read back from ``task_state.last_action`` (the last action
    applied, whoever chose it: :meth:`_apply_action` keeps it), so the
    expert speeds up and slows down smoothly and takes over from anywhere.
    Its ``expert_action`` turns the two arms' plans into one action
    (:meth:`_arms_action`). Its model is the arena, the task's parts
    (:meth:`_add_parts`), the two hands (:meth:`_add_hands`) and the task's
    welds (:meth:`_add_welds`), in that order."""

    arena: ClassVar[str]
    """The name of the task's MJCF model."""
    park: ClassVar[Mapping[str, tuple[float, float]]]
    """Where each hand waits (x, y per arm), at cruise height."""
    speeds: ClassVar[Speeds]
    routing: ClassVar[Routing]
    nominal_quat: ClassVar[np.ndarray]
    """The hand's orientation when a plan names none."""
    turn_limit: ClassVar[str] = "clip"
    """How an angular action beyond the limits is brought back: ``"clip"``
    each axis, or ``"scale"`` all three together (keeps the rotation axis)."""

    def route_ready(self, side: str, target: np.ndarray) -> bool:
        """Whether the hand may descend to its goal (turned to ``target``)."""
        return quat_angle(self.mocap_quat(side), target) < ANGLE_READY

    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, GripperModel]]:
        root = build_arena(self.arena, self.timestep)
        self._add_parts(root)
        grippers = self._add_hands(root)
        self._add_welds(root)
        return compile_model(root), grippers

    def _add_parts(self, root: mjcf.RootElement) -> None:
        """Add the task's bodies to the arena (before the hands)."""
        raise NotImplementedError

    def _add_welds(self, root: mjcf.RootElement) -> None:
        """Add the task's welds between parts, and the mechanisms that switch them."""
        raise NotImplementedError

    def _add_hands(self, root: mjcf.RootElement) -> dict[str, GripperModel]:
        """Add the two grippers, parked over :attr:`park` at cruise height,
        and an inactive grasp weld from each palm to each :attr:`graspable`
        part (a grasp activates it)."""
        home = {side: (*self.park[side], self.routing.cruise) for side in ARM_NAMES}
        grippers = add_grippers(root, home)
        for side in ARM_NAMES:
            for part in self.graspable:
                add_weld(root, grasp_weld(side, part), f"{side}/palm", part)
        return grippers

    def _apply_action(self, a: list[float]) -> None:
        self.task_state.last_action = np.array(a)
        super()._apply_action(a)

    def _arms_action(self, left: ArmPlan, right: ArmPlan) -> np.ndarray:
        """The 16-component action of one plan per arm."""
        action = np.zeros(16, dtype=np.float32)
        action[0:8] = self._plan_action("left", left)
        action[8:16] = self._plan_action("right", right)
        return action

    def _plan_action(self, side: str, plan: ArmPlan) -> np.ndarray:
        out = np.zeros(8)
        p = self.mocap_pos(side)
        target = self.nominal_quat if plan.quat is None else plan.quat
        if plan.route:
            cruise = self.routing.cruise if plan.cruise is None else plan.cruise
            waypoint, end_speed = self._travel(side, plan.goal, self.route_ready(side, target),
                                               cruise)
        else:
            waypoint, end_speed = plan.goal, 0.0
        out[0:3] = np.clip(self._velocity(side, waypoint - p, end_speed)
                           / (MAX_SPEED / self.control_hz), -1.0, 1.0)
        out[3:6] = plan.turn if plan.turn is not None else self._turn_towards(side, target)
        out[6] = plan.grip
        out[7] = 1.0 if plan.trigger else 0.0
        return out

    def _velocity(self, side: str, delta: np.ndarray, end_speed: float) -> np.ndarray:
        """This step's mocap displacement towards a waypoint ``delta`` away
        (:func:`braking_step` from the last step's)."""
        hz = self.control_hz
        k = ARM_NAMES.index(side)
        v = self.task_state.last_action[8 * k: 8 * k + 3] * (MAX_SPEED / hz)  # m a step
        return braking_step(v, delta, end_speed, hz, self.speeds)

    def _travel(self, side: str, goal: np.ndarray, ready: bool,
                cruise: float) -> tuple[np.ndarray, float]:
        """The next waypoint on the way to ``goal`` and the speed to pass it
        at: up to cruise height, across, then straight down once ``ready``
        (a goal close by is approached directly)."""
        r = self.routing
        p = self.mocap_pos(side)
        xy = float(np.linalg.norm(goal[:2] - p[:2]))
        if (xy <= r.xy_ready or (p[2] < cruise - 0.001 and xy <= r.xy_correct)) and ready:
            return goal, 0.0
        if p[2] < cruise - 0.005 and xy > r.xy_correct:
            return np.array([p[0], p[1], cruise]), r.corner_speed
        above = np.array([goal[0], goal[1], max(cruise, goal[2])])
        down = ready and goal[2] < above[2] - 0.005
        return above, r.corner_speed if down else 0.0

    def _turn_towards(self, side: str, target: np.ndarray) -> np.ndarray:
        """The angular action that turns the hand towards ``target``."""
        q = self.mocap_quat(side)
        err = quat_mul(target, np.array([q[0], -q[1], -q[2], -q[3]]))
        if err[0] < 0:
            err = -err
        vel = np.empty(3)
        mujoco.mju_quat2Vel(vel, err, 1.0)
        vel = vel / (MAX_ANG_SPEED / self.control_hz)
        if self.turn_limit == "scale":
            return vel / max(1.0, float(np.abs(vel).max()))
        return np.clip(vel, -1.0, 1.0)

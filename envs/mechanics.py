"""Grasps, snap-fits and screws: attachments switched at runtime.

Every attachment is a weld equality constraint declared (inactive) in the
MJCF and switched on through ``data.eq_active`` only when an explicit
tolerance check passes; its relative pose is the one the bodies have at that
moment, so nothing jumps. Screws are hinge joints with a velocity actuator
that turns them only while a held drill's tip touches the screw head and the
drill's trigger is pressed.

The relative pose of a weld lives in ``model.eq_data``; :class:`Welds` keeps
it with the episode's state so that saving and restoring a simulator state
restores the attachments too.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

from envs.scene import quat_angle

_REL_POS = slice(3, 6)
_REL_QUAT = slice(6, 10)


def add_weld(root: mjcf.RootElement, name: str, body1: str, body2: str) -> None:
    """Declare an inactive weld between two bodies (found by name in ``root``)."""
    b1, b2 = root.find("body", body1), root.find("body", body2)
    if b1 is None or b2 is None:
        raise ValueError(f"weld {name!r}: no body {body1!r} or {body2!r}")
    root.equality.add("weld", name=name, body1=b1, body2=b2, active=False,
                      solref=(0.01, 1.0))


class Welds:
    """Runtime control of the model's attachment welds, by name."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.ids = {model.equality(i).name: i for i in range(model.neq)}

    def is_active(self, name: str) -> bool:
        return bool(self.data.eq_active[self.ids[name]])

    def activate(self, name: str) -> None:
        """Switch a weld on, holding the bodies at their current relative pose."""
        i = self.ids[name]
        b1, b2 = self.model.eq_obj1id[i], self.model.eq_obj2id[i]
        p1, q1 = self.data.xpos[b1], self.data.xquat[b1]
        p2, q2 = self.data.xpos[b2], self.data.xquat[b2]
        q1_inv = np.empty(4)
        mujoco.mju_negQuat(q1_inv, q1)
        rel = np.empty(3)
        mujoco.mju_rotVecQuat(rel, p2 - p1, q1_inv)
        rel_q = np.empty(4)
        mujoco.mju_mulQuat(rel_q, q1_inv, q2)
        self.model.eq_data[i, _REL_POS] = rel
        self.model.eq_data[i, _REL_QUAT] = rel_q
        self.data.eq_active[i] = 1

    def deactivate(self, name: str) -> None:
        self.data.eq_active[self.ids[name]] = 0

    def state(self) -> np.ndarray:
        return self.model.eq_data.copy()

    def restore(self, eq_data: np.ndarray) -> None:
        self.model.eq_data[:] = eq_data


@dataclass(frozen=True)
class Tolerance:
    """Position and angle tolerances of an attachment check."""

    pos: float
    angle_deg: float

    def scaled(self, scale: float) -> Tolerance:
        return Tolerance(self.pos * scale, self.angle_deg * scale)

    def holds(self, pos_err: float, angle_err_rad: float) -> bool:
        return pos_err <= self.pos and np.degrees(angle_err_rad) <= self.angle_deg


def pose_error(data: mujoco.MjData, site_a: int, site_b: int, symmetry: int = 1) -> tuple[
    float, float
]:
    """Position and angle error between two sites; the angle is taken modulo a
    ``symmetry``-fold rotation about site b's z axis."""
    pos_err = float(np.linalg.norm(data.site_xpos[site_a] - data.site_xpos[site_b]))
    qa, qb = np.empty(4), np.empty(4)
    mujoco.mju_mat2Quat(qa, data.site_xmat[site_a])
    mujoco.mju_mat2Quat(qb, data.site_xmat[site_b])
    best = np.pi
    for k in range(max(1, symmetry)):
        qz = np.empty(4)
        mujoco.mju_axisAngle2Quat(qz, np.array([0.0, 0.0, 1.0]), 2 * np.pi * k / max(1, symmetry))
        qbk = np.empty(4)
        mujoco.mju_mulQuat(qbk, qb, qz)
        best = min(best, quat_angle(qa, qbk))
    return pos_err, best


@dataclass
class Screw:
    """A hinge-joint screw driven by a velocity actuator.

    ``turns_to_tighten`` full turns of the hinge tighten it; its tightness in
    [0, 1] is hidden state (a tightened screw looks like an inserted one).
    """

    joint: str
    actuator: str
    head_site: str
    turns_to_tighten: float = 2.0
    speed: float = 4 * np.pi
    """Hinge speed in rad/s while driven."""

    def tightness(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        angle = float(data.joint(self.joint).qpos[0])
        return float(np.clip(angle / (2 * np.pi * self.turns_to_tighten), 0.0, 1.0))

    def drive(self, model: mujoco.MjModel, data: mujoco.MjData, engaged: bool) -> None:
        tight = self.tightness(model, data) >= 1.0
        data.actuator(self.actuator).ctrl[0] = self.speed if engaged and not tight else 0.0


def drill_engaged(data: mujoco.MjData, tip_site: int, head_site: int, held: bool,
                  trigger: bool, tolerance: float) -> bool:
    """Whether a drill turns a screw: held, trigger pressed, tip on the head."""
    if not (held and trigger):
        return False
    return float(np.linalg.norm(data.site_xpos[tip_site] - data.site_xpos[head_site])) <= tolerance

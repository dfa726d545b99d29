"""Reusable MJCF builders for the parts of the assembly tasks.

Each builder adds plain bodies to an ``mjcf`` tree (to ``parent``, the world
body by default) and returns a small record of the compiled element names,
so task code and the attachment classes of :mod:`ltbench.envs.mechanics` refer to
parts by name only:

- :func:`add_box_part`, :func:`add_cylinder_part`: a graspable part on a
  freejoint, its body origin at its centre (where the grippers grasp) and an
  insertion site ``<name>_site`` at its bottom face, z up.
- :func:`add_socket`: a fixed plate whose top face carries the socket site
  ``<name>_site``, z up (the pose a part's insertion site snaps to).
- :func:`add_screw`: a screw head on a hinge about z with a velocity
  actuator, its head site ``<name>_head`` on the top face, z up, and a joint
  range that stops it just past tight.
- :func:`add_drill`: a graspable hand drill (handle, chuck, bit) on a
  freejoint, its tip site ``<name>_tip`` at the end of the bit with z along
  the bit, away from the handle; optionally standing in a fixed fork dock.

Weld equality constraints for grasps and snap-fits are declared separately
with :func:`ltbench.envs.mechanics.add_weld`. Frames as in :mod:`ltbench.envs.scene`: z up,
positions in metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np
import numpy.typing as npt
from dm_control import mjcf

from ltbench.envs.mechanics import Screw

Vec3 = tuple[float, float, float]
RGBA = tuple[float, float, float, float]

SOCKET_HALF = (0.025, 0.025, 0.005)
"""Half sizes of a socket plate (its top face carries the socket site)."""
SCREW_HEAD = (0.008, 0.003)
"""Radius and half height of a screw head."""
SCREW_BOSS = (0.015, 0.012)
"""Radius and half height of the fixed boss a table-mounted screw sits in."""
SCREW_OVERTRAVEL = 0.05
"""How far (radians) past tight the hinge's range lets a screw turn: the
drive stops at tight, the range only catches the last control step's overshoot."""
DRILL_HANDLE_HALF = (0.014, 0.014, 0.03)
DRILL_CHUCK = (0.008, 0.006)
"""Radius and half length of the drill's chuck, below the handle."""
DRILL_BIT = (0.003, 0.017)
"""Radius and half length of the drill's bit, below the chuck."""
DRILL_TIP_BELOW_CENTRE = DRILL_HANDLE_HALF[2] + 2 * DRILL_CHUCK[1] + 2 * DRILL_BIT[1]
"""Distance from the drill's centre (its body origin, where it is grasped) to its tip."""
DOCK_SLOT_HALF = 0.007
"""Half width of the fork dock's slot (the chuck and bit hang in it)."""
DOCK_TINE_HALF = (0.02, 0.008)
"""Half sizes (x, y) of each of the fork dock's two tines."""


@dataclass(frozen=True)
class PartModel:
    """Names of a graspable part's elements after compilation."""

    body: str
    joint: str
    site: str
    """Insertion site at the bottom face, z up."""


@dataclass(frozen=True)
class SocketModel:
    """Names of a socket's elements after compilation."""

    body: str
    site: str
    """Socket site on the plate's top face, z up."""


@dataclass(frozen=True)
class ScrewModel:
    """Names of a screw's elements after compilation."""

    body: str
    joint: str
    actuator: str
    head_site: str
    turns_to_tighten: float
    speed: float

    def mechanism(self) -> Screw:
        """The :class:`ltbench.envs.mechanics.Screw` that drives this screw."""
        return Screw(self.joint, self.actuator, self.head_site, self.turns_to_tighten, self.speed)


@dataclass(frozen=True)
class DrillModel:
    """Names of a drill's elements after compilation."""

    body: str
    joint: str
    tip_site: str
    dock: str | None
    """The fixed dock's body, or ``None``."""


def add_box_part(
    root: mjcf.RootElement, name: str, half_size: Vec3, pos: Vec3, *,
    rgba: RGBA = (0.2, 0.6, 0.3, 1), mass: float = 0.05, parent: mjcf.Element | None = None,
) -> PartModel:
    """A box on a freejoint; ``pos`` is its centre (at rest on the table,
    ``TABLE_Z + half_size[2]``)."""
    body = _free_body(root, name, pos, parent)
    body.add("geom", name=name, type="box", size=half_size, rgba=rgba, mass=mass)
    body.add("site", name=f"{name}_site", pos=(0, 0, -half_size[2]), size=(0.003,),
             rgba=(1, 1, 0, 0.5))
    return PartModel(body=name, joint=f"{name}_free", site=f"{name}_site")


def add_cylinder_part(
    root: mjcf.RootElement, name: str, radius: float, half_height: float, pos: Vec3, *,
    rgba: RGBA = (0.2, 0.3, 0.7, 1), mass: float = 0.05, parent: mjcf.Element | None = None,
) -> PartModel:
    """An upright cylinder on a freejoint; ``pos`` is its centre."""
    body = _free_body(root, name, pos, parent)
    body.add("geom", name=name, type="cylinder", size=(radius, half_height), rgba=rgba,
             mass=mass)
    body.add("site", name=f"{name}_site", pos=(0, 0, -half_height), size=(0.003,),
             rgba=(1, 1, 0, 0.5))
    return PartModel(body=name, joint=f"{name}_free", site=f"{name}_site")


def add_socket(
    root: mjcf.RootElement, name: str, pos: Vec3, *, half_size: Vec3 = SOCKET_HALF,
    rgba: RGBA = (0.3, 0.3, 0.35, 1), parent: mjcf.Element | None = None,
) -> SocketModel:
    """A fixed plate with the socket site on its top face; ``pos`` is the
    plate's bottom centre (on the table: ``z = TABLE_Z``)."""
    body = (parent or root.worldbody).add("body", name=name, pos=pos)
    body.add("geom", name=name, type="box", size=half_size, pos=(0, 0, half_size[2]),
             rgba=rgba)
    body.add("geom", name=f"{name}_mark", type="box", contype=0, conaffinity=0,
             size=(half_size[0] * 0.5, half_size[1] * 0.5, 0.0005),
             pos=(0, 0, 2 * half_size[2]), rgba=(0.9, 0.8, 0.2, 1))
    body.add("site", name=f"{name}_site", pos=(0, 0, 2 * half_size[2]), size=(0.003,),
             rgba=(1, 0, 1, 0.5))
    return SocketModel(body=name, site=f"{name}_site")


def add_screw(
    root: mjcf.RootElement, name: str, pos: Vec3, *, boss: bool = True,
    turns_to_tighten: float = 2.0, speed: float = 4 * np.pi,
    parent: mjcf.Element | None = None,
) -> ScrewModel:
    """A screw head turning about z, driven by a velocity actuator.

    ``pos`` is the bottom of the head: with ``boss`` a fixed boss (cylinder)
    is built below it down to ``pos[2] - 2 * SCREW_BOSS[1]`` (so on the table
    pass ``z = TABLE_Z + 2 * SCREW_BOSS[1]``); without, the head sits
    directly on ``parent`` (a roof, a wheel hub). When not driven the
    actuator holds the head still (its command is zero speed).
    """
    holder = parent or root.worldbody
    if boss:
        holder = holder.add("body", name=f"{name}_boss", pos=pos)
        holder.add("geom", name=f"{name}_boss", type="cylinder", size=SCREW_BOSS,
                   pos=(0, 0, -SCREW_BOSS[1]), rgba=(0.35, 0.35, 0.4, 1))
        head_pos: Vec3 = (0.0, 0.0, 0.0)
    else:
        head_pos = pos
    total = 2 * np.pi * turns_to_tighten
    body = holder.add("body", name=name, pos=head_pos)
    joint = body.add("joint", name=f"{name}_hinge", type="hinge", axis=(0, 0, 1),
                     range=(0, _degrees(total + SCREW_OVERTRAVEL)), limited=True, damping=0.002,
                     frictionloss=0.002, armature=0.001)
    r, h = SCREW_HEAD
    body.add("geom", name=name, type="cylinder", size=(r, h), pos=(0, 0, h), mass=0.01,
             rgba=(0.75, 0.75, 0.8, 1))
    body.add("geom", name=f"{name}_slot", type="box", size=(r * 0.8, 0.001, 0.0004),
             pos=(0, 0, 2 * h), rgba=(0.1, 0.1, 0.1, 1), contype=0, conaffinity=0)
    body.add("site", name=f"{name}_head", pos=(0, 0, 2 * h), size=(0.002,), rgba=(1, 0, 0, 0.5))
    root.actuator.add("velocity", name=f"{name}_drive", joint=joint, kv=0.2,
                      ctrlrange=(-1.5 * speed, 1.5 * speed), forcerange=(-2.0, 2.0))
    return ScrewModel(body=name, joint=f"{name}_hinge", actuator=f"{name}_drive",
                      head_site=f"{name}_head", turns_to_tighten=turns_to_tighten, speed=speed)


def add_drill(
    root: mjcf.RootElement, name: str, pos: Vec3, *, dock: bool = True,
    rgba: RGBA = (0.9, 0.55, 0.1, 1), parent: mjcf.Element | None = None,
) -> DrillModel:
    """A hand drill standing upright, bit down.

    ``pos`` is where the drill stands: with ``dock``, the bottom centre of a
    fixed fork dock (on the table: ``z = TABLE_Z``) whose two tines carry the
    handle while the chuck and bit hang in the slot between them, the tip
    5 mm above ``pos``; without, the drill's centre.
    """
    holder = parent or root.worldbody
    dock_name = None
    centre = pos
    if dock:
        dock_name = f"{name}_dock"
        height = DRILL_TIP_BELOW_CENTRE - DRILL_HANDLE_HALF[2] + 0.005
        base = holder.add("body", name=dock_name, pos=pos)
        for k, sign in enumerate((-1.0, 1.0)):
            base.add("geom", name=f"{dock_name}_{k}", type="box",
                     size=(*DOCK_TINE_HALF, height / 2),
                     pos=(0, sign * (DOCK_SLOT_HALF + DOCK_TINE_HALF[1]), height / 2),
                     rgba=(0.3, 0.3, 0.3, 1))
        centre = (pos[0], pos[1], pos[2] + height + DRILL_HANDLE_HALF[2])
    body = _free_body(root, name, centre, parent)
    body.add("geom", name=f"{name}_handle", type="box", size=DRILL_HANDLE_HALF, rgba=rgba,
             mass=0.15)
    body.add("geom", name=f"{name}_trigger", type="box", size=(0.004, 0.006, 0.008),
             pos=(0, -DRILL_HANDLE_HALF[1] - 0.004, 0.01), rgba=(0.1, 0.1, 0.1, 1),
             contype=0, conaffinity=0, mass=0.001)
    z = -DRILL_HANDLE_HALF[2]
    body.add("geom", name=f"{name}_chuck", type="cylinder", size=DRILL_CHUCK,
             pos=(0, 0, z - DRILL_CHUCK[1]), rgba=(0.2, 0.2, 0.2, 1), mass=0.02)
    z -= 2 * DRILL_CHUCK[1]
    body.add("geom", name=f"{name}_bit", type="cylinder", size=DRILL_BIT,
             pos=(0, 0, z - DRILL_BIT[1]), rgba=(0.7, 0.7, 0.75, 1), mass=0.005)
    body.add("site", name=f"{name}_tip", pos=(0, 0, -DRILL_TIP_BELOW_CENTRE),
             quat=(0, 1, 0, 0), size=(0.002,), rgba=(1, 0, 0, 0.5))
    return DrillModel(body=name, joint=f"{name}_free", tip_site=f"{name}_tip", dock=dock_name)


def set_free_pose(model: mujoco.MjModel, data: mujoco.MjData, body: str,
                  pos: npt.ArrayLike, quat: npt.ArrayLike = (1, 0, 0, 0)) -> None:
    """Put a freejoint body at a world pose, at rest (call ``mj_forward`` after)."""
    b = model.body(body)
    if model.body_jntnum[b.id] != 1 or model.jnt_type[model.body_jntadr[b.id]] != (
            mujoco.mjtJoint.mjJNT_FREE):
        raise ValueError(f"body {body!r} has no freejoint")
    j = int(model.body_jntadr[b.id])
    q = np.asarray(quat, dtype=float)
    qadr, vadr = int(model.jnt_qposadr[j]), int(model.jnt_dofadr[j])
    data.qpos[qadr:qadr + 3] = pos
    data.qpos[qadr + 3:qadr + 7] = q / np.linalg.norm(q)
    data.qvel[vadr:vadr + 6] = 0.0


def set_site_pose(model: mujoco.MjModel, data: mujoco.MjData, site: str,
                  pos: npt.ArrayLike, quat: npt.ArrayLike = (1, 0, 0, 0)) -> None:
    """Put a freejoint body so that one of its sites is at a world pose, at rest."""
    s = model.site(site)
    q_site = np.asarray(quat, dtype=float)
    q_site = q_site / np.linalg.norm(q_site)
    q_inv = np.empty(4)
    mujoco.mju_negQuat(q_inv, model.site_quat[s.id])
    q_body = np.empty(4)
    mujoco.mju_mulQuat(q_body, q_site, q_inv)
    offset = np.empty(3)
    mujoco.mju_rotVecQuat(offset, model.site_pos[s.id], q_body)
    body = model.body(int(model.site_bodyid[s.id])).name
    set_free_pose(model, data, body, np.asarray(pos, dtype=float) - offset, q_body)


def _degrees(radians: float) -> float:
    """MJCF angles are in degrees (the compiler's default, kept by ``build_arena``)."""
    return float(np.degrees(radians))


def _free_body(root: mjcf.RootElement, name: str, pos: Vec3,
               parent: mjcf.Element | None) -> mjcf.Element:
    body = (parent or root.worldbody).add("body", name=name, pos=pos)
    body.add("freejoint", name=f"{name}_free")
    return body

"""The common tabletop scene, built in code with ``dm_control.mjcf``.

A table, a floor, a light without shadows (shadows cost ~50 ms a frame in
software rendering), the four cameras of DESIGN 3.1 and two grippers. Each
gripper is a free body pulled towards a mocap target by a stiff weld
constraint, so the arm's motion is physical and its contacts are real. Parts
are added by the tasks as sub-models or plain bodies.

Frames: x to the right, y away from the robot's base, z up; the table top is
at ``TABLE_Z``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import mujoco
import numpy as np
from dm_control import mjcf

TABLE_Z = 0.75
TABLE_HALF = (0.6, 0.4)
PALM_HALF = (0.035, 0.015, 0.012)
FINGER_LEN = 0.05
FINGER_HALF = (0.006, 0.012, FINGER_LEN / 2)
MAX_OPENING = 0.08
"""Largest distance between the finger pads, in metres."""
TIP_BELOW_PALM = PALM_HALF[2] + FINGER_LEN
"""Distance from the palm's centre (the gripper's reported position) down to the fingertips."""
WELD_SOLREF = (0.004, 1.0)
"""Time constant of the mocap weld: the palm settles within one control step."""


@dataclass(frozen=True)
class GripperModel:
    """Names of the MuJoCo elements of one gripper, after compilation."""

    side: str
    palm: str
    mocap: str
    weld: str
    finger_joints: tuple[str, str]
    finger_actuators: tuple[str, str]
    grasp_site: str
    tip_site: str
    camera: str


def build_gripper(side: str) -> mjcf.RootElement:
    """A parallel-jaw gripper pointing down: a palm and two sliding fingers."""
    model = mjcf.RootElement(model=side)
    model.default.geom.friction = (1.5, 0.01, 0.001)
    model.default.geom.contype = 3  # the grippers touch everything, pads included
    model.default.geom.conaffinity = 3
    palm = model.worldbody.add("body", name="palm", gravcomp=1)
    rgba = (0.25, 0.3, 0.35, 1) if side == "left" else (0.35, 0.3, 0.25, 1)
    palm.add("geom", name="palm", type="box", size=PALM_HALF, rgba=rgba, mass=0.4)
    palm.add("site", name="grasp", pos=(0, 0, -PALM_HALF[2] - 0.03), size=(0.004,))
    palm.add("site", name="tip", pos=(0, 0, -TIP_BELOW_PALM), size=(0.004,))
    palm.add(
        # Off the fingers' seam: a ray along it would hit or miss on rounding noise.
        "camera", name="wrist", pos=(0.01, 0.03, -PALM_HALF[2] - 0.005),
        xyaxes=(1, 0, 0, 0, 1, 0), fovy=75,
    )
    for name, sign in (("finger_a", -1.0), ("finger_b", 1.0)):
        finger = palm.add("body", name=name, pos=(0, 0, -PALM_HALF[2]), gravcomp=1)
        joint = finger.add(
            "joint", name=name, type="slide", axis=(sign, 0, 0),
            range=(0, MAX_OPENING / 2), damping=2.0, armature=0.01, solreflimit=(0.004, 1),
        )
        finger.add(
            "geom", name=name, type="box", size=FINGER_HALF, mass=0.05,
            pos=(sign * FINGER_HALF[0], 0, -FINGER_LEN / 2), rgba=(0.15, 0.15, 0.15, 1),
        )
        model.actuator.add(
            "position", name=name, joint=joint, kp=300, ctrlrange=(0, MAX_OPENING / 2),
            forcerange=(-40, 40),
        )
    model.contact.add("exclude", body1="finger_a", body2="finger_b")
    return model


def build_arena(name: str, timestep: float) -> mjcf.RootElement:
    """The table, floor, light and cameras, without robot or parts."""
    root = mjcf.RootElement(model=name)
    root.option.timestep = timestep
    root.option.integrator = "implicitfast"
    root.visual.quality.shadowsize = 0
    root.visual.get_children("global").offwidth = 640
    root.visual.get_children("global").offheight = 480
    root.asset.add(
        "texture", name="grid", type="2d", builtin="checker", width=64, height=64,
        rgb1=(0.8, 0.8, 0.8), rgb2=(0.7, 0.7, 0.7),
    )
    root.asset.add("material", name="grid", texture="grid", texrepeat=(8, 8))
    wb = root.worldbody
    wb.add("light", name="key", pos=(0, -0.6, 2.2), dir=(0, 0.3, -1), castshadow=False,
           diffuse=(0.8, 0.8, 0.8))
    wb.add("geom", name="floor", type="plane", size=(3, 3, 0.1), material="grid")
    wb.add(
        "geom", name="table", type="box", size=(*TABLE_HALF, 0.02),
        pos=(0, 0, TABLE_Z - 0.02), rgba=(0.55, 0.42, 0.3, 1),
    )
    for x in (-1, 1):
        for y in (-1, 1):
            wb.add(
                "geom", type="cylinder", size=(0.02, (TABLE_Z - 0.04) / 2),
                pos=(x * (TABLE_HALF[0] - 0.05), y * (TABLE_HALF[1] - 0.05), (TABLE_Z - 0.04) / 2),
                rgba=(0.4, 0.3, 0.2, 1), contype=0, conaffinity=0,
            )
    wb.add("camera", name="top", pos=(0, 0, TABLE_Z + 1.1), xyaxes=(1, 0, 0, 0, 1, 0), fovy=50)
    wb.add(
        "camera", name="bottom", pos=(0, -0.85, TABLE_Z + 0.2),
        xyaxes=(1, 0, 0, 0, 0.25, 0.85), fovy=60,
    )
    return root


def add_grippers(root: mjcf.RootElement, home: dict[str, tuple[float, float, float]]) -> dict[
    str, GripperModel
]:
    """Attach both grippers, each welded to its own mocap target at ``home``."""
    out = {}
    for side in ("left", "right"):
        gripper = build_gripper(side)
        frame = root.attach(gripper)
        frame.pos = home[side]
        frame.add("freejoint", name="free")
        mocap = root.worldbody.add("body", name=f"{side}_mocap", mocap=True, pos=home[side])
        palm = gripper.find("body", "palm")
        root.equality.add(
            "weld", name=f"{side}_weld", body1=mocap, body2=palm, solref=WELD_SOLREF,
        )
        out[side] = GripperModel(
            side=side,
            palm=f"{side}/palm",
            mocap=f"{side}_mocap",
            weld=f"{side}_weld",
            finger_joints=(f"{side}/finger_a", f"{side}/finger_b"),
            finger_actuators=(f"{side}/finger_a", f"{side}/finger_b"),
            grasp_site=f"{side}/grasp",
            tip_site=f"{side}/tip",
            camera=f"{side}/wrist",
        )
    return out


def compile_model(root: mjcf.RootElement) -> mujoco.MjModel:
    """Compile an ``mjcf`` tree with the ``mujoco`` bindings."""
    return mujoco.MjModel.from_xml_string(root.to_xml_string(), root.get_assets())


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, a, b)
    return out


def axis_quat(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    """The unit quaternion of a rotation by ``angle`` (radians) about ``axis``."""
    q = np.empty(4)
    mujoco.mju_axisAngle2Quat(q, np.array(axis, dtype=float), angle)
    return q


def quat_angle(a: np.ndarray, b: np.ndarray) -> float:
    """The rotation angle between two unit quaternions, in radians."""
    d = abs(float(np.dot(a, b)))
    return 2.0 * float(np.arccos(min(1.0, d)))


def euler_delta_quat(rpy: Sequence[float]) -> np.ndarray:
    """A small world-frame rotation from roll, pitch and yaw increments: the
    yaw turn times the pitch turn times the roll turn.

    The turns are computed in Python floats (the same numbers as
    ``mju_axisAngle2Quat``); the products are ``mju_mulQuat``'s, whose
    arithmetic Python floats do not reproduce."""
    roll, pitch, yaw = rpy
    out, product = np.array(axis_turn(0, roll)), np.empty(4)
    mujoco.mju_mulQuat(product, np.array(axis_turn(1, pitch)), out)
    mujoco.mju_mulQuat(out, np.array(axis_turn(2, yaw)), product)
    return out


def axis_turn(axis: int, angle: float) -> tuple[float, float, float, float]:
    """The quaternion of a turn by ``angle`` (radians) about world axis
    ``axis`` (0, 1, 2 for x, y, z): ``mju_axisAngle2Quat``'s numbers."""
    if angle == 0:
        return (1.0, 0.0, 0.0, 0.0)
    s = math.sin(angle * 0.5)
    return (math.cos(angle * 0.5), (axis == 0) * s, (axis == 1) * s, (axis == 2) * s)

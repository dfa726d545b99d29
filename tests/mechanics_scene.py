"""Mechanics-v0: a test-only task that exercises every attachment mechanism.

One graspable square peg, one socket it snaps into, one screw and a
graspable drill standing in a fork dock, all built from ``ltbench.envs.parts``. It
is not registered; the tests build it directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import mujoco
import numpy as np

from ltbench.core.types import ARM_NAMES
from ltbench.envs.base import LtbenchEnv, grasp_weld
from ltbench.envs.mechanics import Drill, SnapFit, add_weld, drive_screws, reduce_symmetry
from ltbench.envs.parts import (
    SCREW_BOSS,
    add_box_part,
    add_drill,
    add_screw,
    add_socket,
    set_free_pose,
)
from ltbench.envs.rubric import PrefixRubric, RubricResult
from ltbench.envs.scene import TABLE_Z, GripperModel, add_grippers, build_arena, compile_model

PEG_HALF = (0.012, 0.012, 0.03)
PEG_XY = (-0.15, 0.0)
SOCKET_XY = (0.0, 0.12)
SCREW_XY = (0.15, 0.12)
DRILL_XY = (0.25, -0.1)
HOME_Z = TABLE_Z + 0.2
HOME = {"left": (-0.35, -0.25, HOME_Z), "right": (0.35, -0.25, HOME_Z)}
PEG_SYMMETRY = 4
SNAP_WELD = "peg_in_socket"


@dataclass
class MechanicsState:
    peg_grasped: bool = False
    """Latched once a gripper has held the peg."""


class MechanicsEnv(LtbenchEnv):
    """Grasp the peg, snap it into the socket, tighten the screw with the drill.

    ## Description
    A test scene for ``ltbench.envs.mechanics``: a 2.4 x 2.4 x 6 cm square peg (4-fold
    symmetric about its vertical axis), a socket plate, a table-mounted screw
    (two turns to tighten) and a drill standing in a fork dock.

    ## Observation Space
    ``objects`` rows: ``peg`` (orientation reduced modulo a quarter turn),
    ``socket``, ``screw`` (the head's position, its boss's orientation: the
    hinge angle is not observed), ``drill``. ``hidden``: the screw's
    tightness.

    ## Rubric
    ``peg_grasped`` 1/3, ``peg_inserted`` 2/3 (the snap weld is active),
    ``screw_tightened`` 1.0 (tightness 1), scored as the longest in-order
    prefix.

    ## Starting State
    The peg at ``PEG_XY`` (jittered by up to 5 mm from ``np_random``), the
    grippers at ``HOME``.

    ## Version History
    - v0: first version (test only, not registered).
    """

    task_id: ClassVar[str] = "test/Mechanics-v0"
    object_names: ClassVar[tuple[str, ...]] = ("peg", "socket", "screw", "drill")
    stage_names: ClassVar[tuple[str, ...]] = (
        "peg_grasped", "peg_inserted", "screw_tightened", "done"
    )
    hidden_names: ClassVar[tuple[str, ...]] = ("screw_tightness",)
    graspable: ClassVar[tuple[str, ...]] = ("peg", "drill")
    task_state: MechanicsState

    # ------------------------------------------------------------------ build
    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, GripperModel]]:
        root = build_arena("mechanics", self.timestep)
        self.peg = add_box_part(root, "peg", PEG_HALF, (*PEG_XY, TABLE_Z + PEG_HALF[2]))
        self.socket = add_socket(root, "socket", (*SOCKET_XY, TABLE_Z))
        self.screw_model = add_screw(root, "screw", (*SCREW_XY, TABLE_Z + 2 * SCREW_BOSS[1]))
        self.drill_model = add_drill(root, "drill", (*DRILL_XY, TABLE_Z))
        grippers = add_grippers(root, HOME)
        for side in ARM_NAMES:
            for part in self.graspable:
                add_weld(root, grasp_weld(side, part), f"{side}/palm", part)
        add_weld(root, SNAP_WELD, self.socket.body, self.peg.body)
        self.snap = SnapFit(self.peg.site, self.socket.site, SNAP_WELD, symmetry=PEG_SYMMETRY)
        self.screw = self.screw_model.mechanism()
        self.drill = Drill(self.drill_model.body, self.drill_model.tip_site)
        return compile_model(root), grippers

    # ------------------------------------------------------------- accessors
    def screw_tightness(self) -> float:
        return self.screw.tightness(self.model, self.data)

    def peg_inserted(self) -> bool:
        return self.snap.is_snapped(self)

    def site_pos(self, site: str) -> np.ndarray:
        return self.data.site(site).xpos.copy()

    # ------------------------------------------------------------- task logic
    def _initialize_episode(self, options: dict[str, Any]) -> None:
        jitter = self.np_random.uniform(-0.005, 0.005, size=2)
        set_free_pose(self.model, self.data, self.peg.body,
                      (PEG_XY[0] + jitter[0], PEG_XY[1] + jitter[1], TABLE_Z + PEG_HALF[2]))
        for side, pos in HOME.items():
            self.place_gripper(side, pos)
        self.task_state = MechanicsState()

    def _grasp_allowed(self, side: str, part: str) -> bool:
        installed = part == self.peg.body and self.snap.is_snapped(self)
        return super()._grasp_allowed(side, part) and not installed

    def _after_control_step(self) -> None:
        if any(self.holding(side) == self.peg.body for side in ARM_NAMES):
            self.task_state.peg_grasped = True
        self.snap.update(self)
        drive_screws(self, self.drill, [self.screw])

    def _rubric(self) -> RubricResult:
        rubric = PrefixRubric([("peg_grasped", 1 / 3), ("peg_inserted", 2 / 3),
                               ("screw_tightened", 1.0)])
        if self.task_state.peg_grasped:
            rubric.reach("peg_grasped")
        if self.peg_inserted():
            rubric.reach("peg_inserted")
        if self.screw.is_tight(self.model, self.data):
            rubric.reach("screw_tightened")
        return rubric.result(self.stage_names)

    def _hidden(self) -> np.ndarray:
        return np.array([self.screw_tightness()])

    def _object_poses(self, bodies: np.ndarray | None = None) -> np.ndarray:
        poses = np.zeros((len(self.object_names), 7))
        for i, name in enumerate(self.object_names):
            poses[i, :3] = self.data.body(name).xpos
            poses[i, 3:] = self.data.body(name).xquat
        peg, screw = self.object_names.index("peg"), self.object_names.index("screw")
        poses[peg, 3:] = reduce_symmetry(poses[peg, 3:], PEG_SYMMETRY)
        poses[screw, 3:] = self.data.body(f"{self.screw_model.body}_boss").xquat
        return poses

    @property
    def instruction(self) -> str:
        return "insert the peg, then tighten the screw with the drill"

    def expert_action(self) -> np.ndarray:
        """A do-nothing action (the scene has no scripted expert)."""
        return np.zeros(16, dtype=np.float32)

    # ------------------------------------------------------- state helpers
    def open_fingers(self, side: str) -> None:
        """Open a gripper's fingers fully, at rest (a state, not an action)."""
        for name in self.grippers[side].finger_joints:
            joint = self.data.joint(name)
            joint.qpos[0] = self.model.jnt_range[joint.id, 1]
            joint.qvel[0] = 0.0
        for name in self.grippers[side].finger_actuators:
            self.data.actuator(name).ctrl[0] = self.model.actuator_ctrlrange[
                self.model.actuator(name).id, 1]
        mujoco.mj_forward(self.model, self.data)

    def teleport_arm(self, side: str, delta: np.ndarray) -> None:
        """Shift a gripper, its mocap target and what it holds by ``delta``."""
        self.place_gripper(side, self.palm_pos(side) + delta,
                           self.data.body(self.grippers[side].palm).xquat.copy())
        palm_dof = int(self.model.jnt_dofadr[self.model.joint(f"{side}/free/").id])
        self.data.qvel[palm_dof:palm_dof + 6] = 0.0
        held = self.holding(side)
        if held is not None:
            body = self.data.body(held)
            set_free_pose(self.model, self.data, held, body.xpos + delta, body.xquat.copy())
        mujoco.mj_forward(self.model, self.data)

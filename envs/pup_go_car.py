"""PupGoCar-v0: the 14-milestone car assembly of the paper (DESIGN 3.3).

The file follows the car: geometry and layout constants, the 14 milestones
and the expert's timings, then `PupGoCarEnv` with its drill and screws, the
MJCF builders of car body and drill, and the two hooks that undo a step
(`remove_roof`, `remove_tire`).
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np
from dm_control import mjcf

from ltbench.core.types import ARM_NAMES, TaskSpec
from ltbench.envs.base import WORKSPACE_LOW, grasp_weld
from ltbench.envs.mechanics import (
    DRILL_TOLERANCE,
    Drill,
    SnapFit,
    Tolerance,
    add_weld,
    drill_engaged,
    drive_screws,
    holder,
    pose_error,
    site_distance,
)
from ltbench.envs.motion import ANGLE_READY, ArmPlan, Routing, ScriptedArmsEnv, Speeds
from ltbench.envs.parts import add_screw, set_free_pose
from ltbench.envs.perturbation import Hook, PerturbationSchedule
from ltbench.envs.rubric import PrefixRubric, RubricResult
from ltbench.envs.scene import (
    PALM_HALF,
    TABLE_Z,
    GripperModel,
    axis_quat,
    quat_angle,
    quat_mul,
)
from ltbench.envs.specs import PUP_GO_CAR

# ------------------------------------------------------------------ geometry
CAR_HALF = (0.07, 0.035, 0.04)
"""Half sizes of the car body (x along the car, y across, z up); it rests on the table."""
HANDLE_HALF = (0.02, 0.01, 0.01)
HANDLE_POS = (-CAR_HALF[0] - HANDLE_HALF[0], 0.0, -CAR_HALF[2] + 0.022)
"""The handle sticks out of the car's rear (-x) face near its bottom: the left
gripper grasps it to flip the car."""
ROOF_HALF = (0.05, 0.03, 0.015)
ROOF_POST = (0.005, 0.005)
"""Radius and half height of the four posts on the roof's top corners (the
flipped car stands on them; they are taller than the screw head)."""
TIRE_RADIUS, TIRE_HALF_HEIGHT = 0.028, 0.015
TIRE_SEAT = (0.03, 0.0, -CAR_HALF[2])
"""The axle's seat on the car's underside (car frame); it faces up once the car is flipped."""
DRILL_HANDLE_HALF = (0.045, 0.009, 0.009)
"""The drill's handle: a bar along x, grasped by the left hand at -x and the
right hand at +x of its centre (the drill's body origin)."""
DRILL_MOTOR_HALF = (0.008, 0.006, 0.02)
DRILL_CHUCK = (0.006, 0.006)
DRILL_BIT = (0.0025, 0.015)
DRILL_TIP_BELOW = DRILL_HANDLE_HALF[2] + 2 * (DRILL_MOTOR_HALF[2] + DRILL_CHUCK[1] + DRILL_BIT[1])
"""Distance from the drill's centre down to its tip."""
DRILL_GRIP = {"left": np.array([-0.018, 0.0, 0.008]), "right": np.array([0.018, 0.0, 0.008])}
"""Where each hand's grasp site goes on the drill (drill frame): side by side,
so the drill can be handed from one hand to the other."""
DOCK_POST_X = 0.038
DOCK_HEIGHT = DRILL_TIP_BELOW + 0.01 - DRILL_HANDLE_HALF[2]
"""The dock's two posts carry the handle's ends; the tip hangs 1 cm above the table."""
SCREW_TURNS = 3.0
"""Turns (at 2 turns/s) that tighten a screw."""

# ------------------------------------------------------------------- layout
CAR_XY = (0.08, 0.06)
ROOF_XY = (-0.28, -0.12)
TIRE_XY = (0.33, -0.15)
DOCK_XY = (0.25, 0.25)
JITTER = 0.02
"""Each part's start position is jittered by up to this much on x and y."""
CRUISE_Z = TABLE_Z + 0.34
"""Palm height at which the expert travels."""
PARK = {"left": (-0.42, -0.25), "right": (0.45, -0.25)}
HANDOFF = np.array([0.22, -0.06, CRUISE_Z - DRILL_GRIP["left"][2] - PALM_HALF[2] - 0.03])
"""Where the drill's centre is held while it changes hands."""
NOMINAL_QUAT = np.array([np.cos(np.pi / 4), 0.0, 0.0, np.sin(np.pi / 4)])
"""The grippers' working orientation: fingers down, closing along y."""
FLIP_LIFT_Z = TABLE_Z + 0.24
"""Palm height at which the left hand turns the car over."""

# ------------------------------------------------------------------ rubric
MILESTONES = (
    ("pick_roof", 0.05), ("place_roof", 0.10), ("insert_roof_screw", 0.25),
    ("pick_drill", 0.30), ("drill_on_roof_screw", 0.35), ("tighten_roof_screw", 0.45),
    ("hand_drill_right", 0.50), ("flip_car", 0.55), ("pick_tire", 0.60),
    ("insert_tire", 0.75), ("pick_drill_again", 0.80), ("drill_on_wheel_screw", 0.85),
    ("tighten_wheel_screw", 0.90), ("hand_drill_left", 1.0),
)
M = {name: k for k, (name, _) in enumerate(MILESTONES)}
"""Milestone index by name."""
PLACE_TOLERANCE = Tolerance(pos=0.02, angle_deg=20.0)
"""The roof counts as placed when it touches the car with its seat site this close."""
FLIPPED_COS = float(np.cos(np.radians(10.0)))
"""The car is upside down when its up axis is within 10 degrees of straight down."""
REST_SPEED, REST_ANG_SPEED = 0.02, 0.3
"""The flipped car is stable below these speeds (m/s, rad/s), not held."""
MAX_WHEEL_ATTEMPTS = 2
LIFTED_OFF = 0.02
"""A drill tip this far (m) from a screw head has left it (a takeover's
wrong branch, :meth:`PupGoCarEnv.wrong_branch`): over three times the
engagement tolerance."""
POSE_RESOLUTION_M = 0.001
QUAT_RESOLUTION = 0.001
"""Object poses are observed at a tracker's resolution: a resting part's
sub-micrometre creep (a screw's reaction torque, contact drift) would
otherwise tell elapsed time, and so the stage, to a linear probe."""
_RESOLUTION = np.array([POSE_RESOLUTION_M] * 3 + [QUAT_RESOLUTION] * 4)
"""The resolution of each column of a pose (position, quaternion)."""

# ------------------------------------------------------------------ expert
FAST = 0.12
"""The expert's travelling speed in m/s."""
START_SPEED = 0.015
"""The speed (m/s) at which a motion from rest starts."""
ACCEL = 0.135
"""How fast the expert speeds up at most (m/s^2; 0.03 action units a step at 30 Hz)."""
DECEL = 0.36
"""How fast the expert slows down and turns at most (m/s^2). It brakes on the
curve ``sqrt(2 * DECEL * distance)``, so it arrives at a goal at rest."""
CORNER_SPEED = 0.045
"""The speed (m/s) at which the expert's route turns a corner (up, across, down).

With these, two observations within the audit's 5 mm are never followed by
expert chunks that differ by more than its 0.25 unless the hidden state
differs (DESIGN 3.2): a slow approach followed at once by a fast departure,
or a wait with nothing observable changing, would be."""
SPEEDS = Speeds(FAST, START_SPEED, ACCEL, DECEL)
GRASP_DEPTH = PALM_HALF[2] + 0.03
"""The grasp site's depth below the palm's centre."""
XY_READY = 0.003
"""The expert starts a vertical descent when this close above its goal."""
XY_CORRECT = 0.015
"""Below cruise height, a goal this close is approached directly."""
FLIP_RATE = 0.6
"""The expert's turn rate (in units of ``MAX_ANG_SPEED``) while flipping."""


@dataclass
class PupGoCarState:
    """Everything Pup Go Car keeps per episode, besides the simulator."""

    layout: dict[str, np.ndarray] = field(default_factory=dict)
    reached: int = 0
    """How many milestones, from the first, have been reached (in order)."""
    failed_attempts: int = 0
    """Wheel-assembly attempts that ended with the tire let go, not inserted."""
    tire_held: bool = False
    broken: str | None = None
    last_action: np.ndarray = field(default_factory=lambda: np.zeros(16))
    """The last action applied (clipped), whoever chose it: the expert reads the
    arms' velocities from it, so it speeds up and slows down smoothly."""


class PupGoCarEnv(ScriptedArmsEnv):
    """Assemble the roof and the first wheel of the toy car "Pup Go Car".

    ## Description
    A bimanual tabletop (DESIGN 3.1) with a car body (14 x 7 x 8 cm, a
    handle sticking out of its rear face near the bottom), a yellow roof
    (10 x 6 x 3 cm, its screw in the middle of its top face and four posts on
    its corners), a tire (5.6 cm across, its screw in the hub) and a drill
    (a bar handle over a motor, chuck and bit) standing in a two-post dock.
    The left hand picks the roof and places it on the car, where its screw
    snaps into the hole (a snap-fit); it picks the drill, puts the tip on the
    roof screw and tightens it (three turns with the trigger held), then
    hands the drill to the right hand. The right hand docks the drill while
    the left grasps the handle, lifts the car, turns it over (a 180 degree
    pitch of the gripper: nothing is teleported) and sets it down upside
    down, its axle seat facing up. The right hand picks the tire and inserts
    it on the axle (a snap-fit), picks the drill again, tightens the wheel
    screw and hands the drill back to the left hand.

    ## Action Space
    The framework's 16-dimensional action (``ltbench.envs.base``): per arm
    ``[dx, dy, dz, droll, dpitch, dyaw, grip, trigger]``. The trigger turns
    a screw while the drill is held and its tip is on the screw head.

    ## Observation Space
    The framework's observation. ``objects`` rows, in order: ``car_body``,
    ``roof``, ``tire``, ``drill`` (body centre, quaternion, visible flag;
    the screws turn inside roof and tire and are not observed), as a pose
    tracker reports them: positions rounded to 1 mm, quaternion components
    to 0.001 (then normalised). ``hidden`` (privileged):
    ``roof_screw_tightness`` in [0, 1], ``roof_screw_tight`` (1 once
    tight), ``wheel_screw_tightness``, ``wheel_screw_tight``. Instruction:
    ``"put the roof on the car and screw it tight, flip the car, then mount
    the tire and screw it tight"``.

    ## Rubric
    Fourteen milestones with the paper's values, checked in order, at most
    one per control step (each is reached only after the one before it):
    ``pick_roof`` 0.05 (a gripper holds the roof), ``place_roof`` 0.10 (the
    roof touches the car with its seat site within 2 cm and 20 degrees of
    the roof seat), ``insert_roof_screw`` 0.25 (the roof's snap-fit is
    active: let go within 5 mm and 10 degrees), ``pick_drill`` 0.30,
    ``drill_on_roof_screw`` 0.35 (the held drill's tip within 6 mm of the
    screw head, the bit within 20 degrees of its axis), ``tighten_roof_screw``
    0.45 (tightness 1), ``hand_drill_right`` 0.50 (the right hand holds the
    drill, the left does not), ``flip_car`` 0.55 (the car upside down within
    10 degrees, not held, slower than 2 cm/s and 0.3 rad/s), ``pick_tire``
    0.60, ``insert_tire`` 0.75 (the tire's snap-fit on the axle seat:
    5 mm, 10 degrees), ``pick_drill_again`` 0.80, ``drill_on_wheel_screw``
    0.85, ``tighten_wheel_screw`` 0.90, ``hand_drill_left`` 1.0. Where
    ltbench differs from the paper, and why: the paper's 0.35 and 0.85 are
    "the drill tip contacts the screw"; here the tip engages within 6 mm
    and the expert holds it 1 mm above the head, without contact. A pressed
    tip was tried (the bit in contact, the expert pressing 0.5 mm onto the
    head and holding still): the press tilts the hand by about 0.05 degrees
    and the drill settles over the tightening, so one observation tells the
    tightening from the lifting that follows. The stage probe at 30 Hz went
    from 0.56 and 0.50 (roof, wheel screw) to 0.86 and 0.81, against the
    hidden tightness the task is built on, while the audit still found the
    screws aliased within its 5 mm and 3 degrees. So the contact the paper
    names is kept out until it can be made to show nothing of the screw's
    progress. The score is
    the value of the last milestone of the in-order prefix, so a skipped
    milestone caps it; the parts (``rubric/<milestone>``) are the
    increments and add up to it. Tolerances scale with ``tolerance_scale``.
    At most two wheel-assembly attempts: an attempt fails when the tire
    leaves a gripper without snapping in; the second failure breaks the
    rule and ends the episode with the score it had.

    ## Aliasing
    Screw tightness is hidden: a tightened screw looks exactly like an
    inserted one. The aliased decision points are the drill on the roof
    screw and the drill on the wheel screw: with the tip on the head, the
    expert keeps the trigger pressed and stays (not yet tight) or lifts away
    (tight), and on the way down to the screw and up from it the observations
    match (within the audit's 5 mm) while the motions are opposite; ``hidden``
    (the tightnesses and tight flags) removes them all. Nothing else is
    aliased because the expert moves smoothly: a motion from rest starts at
    1.5 cm/s and speeds up by at most 0.135 m/s^2, it brakes (at most
    0.36 m/s^2) so as to arrive at rest, its route turns its corners at
    4.5 cm/s, and it never waits while nothing observable changes (a grasp
    or a release flips a holding flag and moves the fingers). An expert that
    crept over its last centimetre and then left at full speed made one
    observation precede a slow and a fast chunk at every pick, place and
    hand-off (507 points with ``hidden`` over ten episodes). Measured by
    ``ltbench audit`` at 30 Hz over seeds 0-9: 7958 aliased decision points
    without ``hidden``, all at the two screws (stage pairs
    ``tighten_roof_screw|hand_drill_right`` 2568,
    ``drill_on_roof_screw|hand_drill_right`` 938,
    ``tighten_roof_screw|tighten_roof_screw`` 392, and for the wheel screw
    2752, 828 and 480), and none with it. At ``control_hz=10`` (chunks of
    five steps) 17 remain with ``hidden`` over seeds 0-4 (37 for the old
    expert), most at the drill pick, where a first grasp can slip and be
    retried.

    The stage probe's aliased stage pairs are (``tighten_roof_screw``,
    ``hand_drill_right``) and (``tighten_wheel_screw``, ``hand_drill_left``):
    the drill resting on the screw before it is tight and its first
    centimetre up after. The lift starts slowly, so those first steps look
    like the rest (a lift at full speed was readable from one observation,
    83%, and hid the planted leak, 83%). Measured by ``ltbench
    probe-stage`` at 30 Hz (12 training, 6 test episodes): 0.56 plain, 1.00
    with ``hidden``, 1.00 with the planted leak (the car's z lowered 2 mm)
    for the roof pair; 0.50, 1.00, 1.00 for the wheel pair. The way down and
    the way up are not declared probe pairs: the held drill lags the palm by
    about a millimetre, on opposite sides going down and up, which a probe
    on a single observation can read as the direction of motion.

    ## Starting State
    From ``np_random``: the car, roof, tire and drill dock each within 2 cm
    (x and y) of their nominal spots (car in the middle, roof front left,
    tire front right, dock back right); the grippers parked 34 cm above
    the table on either side, fingers down.

    ## Episode End
    Success after ``hand_drill_left``, or a broken rule (a second failed
    wheel attempt). The time limit (180 s of simulated time, at every
    control rate) truncates. The
    expert needs about 90 s (2650 to 2710 control steps at 30 Hz).

    ## Perturbations
    - ``remove_roof``: a hand unscrews the installed roof (tightness 0) and
      puts it back on its start spot; it undoes every milestone from
      ``place_roof`` on (only while the car is upright and the roof is
      installed; otherwise nothing happens). Default: 1 s after stage
      ``pick_drill`` begins (the roof is in).
    - ``remove_tire``: the same for the installed tire (from ``insert_tire``
      on). Default: 1 s after stage ``pick_drill_again`` begins.
    Each firing is recorded in ``info["fired"]`` with whether the score
    climbed back to its value before the firing (recovered).

    ## Arguments
    Those of ``LtbenchEnv`` (``obs_mode``, ``control_hz``,
    ``tolerance_scale``, ``image_size``, ``perturbations``); one mode,
    ``language``, and one configuration.

    ## Version History
    - v0: first version.
    """

    task: ClassVar[TaskSpec] = PUP_GO_CAR
    arena: ClassVar[str] = "pup_go_car"
    park: ClassVar[dict[str, tuple[float, float]]] = PARK
    speeds: ClassVar[Speeds] = SPEEDS
    routing: ClassVar[Routing] = Routing(CRUISE_Z, XY_READY, XY_CORRECT, CORNER_SPEED)
    nominal_quat: ClassVar[np.ndarray] = NOMINAL_QUAT
    turn_limit: ClassVar[str] = "clip"
    task_id: ClassVar[str] = PUP_GO_CAR.id
    object_names: ClassVar[tuple[str, ...]] = ("car_body", "roof", "tire", "drill")
    stage_names: ClassVar[tuple[str, ...]] = (*(name for name, _ in MILESTONES), "done")
    hidden_names: ClassVar[tuple[str, ...]] = (
        "roof_screw_tightness", "roof_screw_tight", "wheel_screw_tightness", "wheel_screw_tight")
    graspable: ClassVar[tuple[str, ...]] = ("roof", "tire", "drill", "car_handle")
    aliased_stage_pairs: ClassVar[tuple[tuple[str, str], ...]] = (
        ("tighten_roof_screw", "hand_drill_right"), ("tighten_wheel_screw", "hand_drill_left"),
    )
    leak_object: ClassVar[tuple[str, int]] = ("car_body", 2)
    """The coordinate the stage probe's planted-leak control offsets (the car's z)."""
    task_state: PupGoCarState
    _rubric_cache: ClassVar[dict[tuple[int, str | None], RubricResult]] = {}

    # ------------------------------------------------------------------ build
    def _add_parts(self, root: mjcf.RootElement) -> None:
        _add_car(root)
        roof = _free_box(root, "roof", ROOF_HALF, (*ROOF_XY, TABLE_Z + ROOF_HALF[2]),
                         (0.95, 0.8, 0.1, 1), 0.1)
        for sx in (-1, 1):
            for sy in (-1, 1):
                roof.add("geom", type="cylinder", size=ROOF_POST, rgba=(0.85, 0.7, 0.1, 1),
                         pos=(sx * (ROOF_HALF[0] - 0.008), sy * (ROOF_HALF[1] - 0.008),
                              ROOF_HALF[2] + ROOF_POST[1]), mass=0.002)
        tire = root.worldbody.add("body", name="tire",
                                  pos=(*TIRE_XY, TABLE_Z + TIRE_HALF_HEIGHT))
        tire.add("freejoint", name="tire_free")
        tire.add("geom", name="tire", type="cylinder", size=(TIRE_RADIUS, TIRE_HALF_HEIGHT),
                 rgba=(0.1, 0.1, 0.1, 1), mass=0.05)
        tire.add("site", name="tire_site", pos=(0, 0, -TIRE_HALF_HEIGHT), size=(0.003,))
        self.roof_screw_model = add_screw(root, "roof_screw", (0, 0, ROOF_HALF[2]), boss=False,
                                          turns_to_tighten=SCREW_TURNS, parent=roof)
        self.wheel_screw_model = add_screw(root, "wheel_screw", (0, 0, TIRE_HALF_HEIGHT),
                                           boss=False, turns_to_tighten=SCREW_TURNS, parent=tire)
        _add_drill(root)

    def _add_welds(self, root: mjcf.RootElement) -> None:
        add_weld(root, "roof_in_car", "car_body", "roof")
        add_weld(root, "tire_on_car", "car_body", "tire")
        self.roof_snap = SnapFit("roof_site", "roof_seat", "roof_in_car")
        self.tire_snap = SnapFit("tire_site", "tire_seat", "tire_on_car", symmetry=36)
        self.roof_screw = self.roof_screw_model.mechanism()
        self.wheel_screw = self.wheel_screw_model.mechanism()
        self.drill = Drill("drill", "drill_tip")

    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, GripperModel]]:
        model, grippers = super()._build_model()
        self._ids_bit = model.geom("drill_bit").id
        self._ids_screw = {name: model.geom(name).id for name in ("roof_screw", "wheel_screw")}
        self._car_body = model.body("car_body").id
        self._site = {name: model.site(name).id for name in (
            "roof_site", "roof_seat", "drill_tip", "roof_screw_head", "wheel_screw_head")}
        self._drill_grasps = [(side, model.equality(grasp_weld(side, "drill")).id)
                              for side in ARM_NAMES]
        return model, grippers

    # ------------------------------------------------------------- accessors
    def site_pos(self, site: str) -> np.ndarray:
        return self.data.site(site).xpos.copy()

    def body_pos(self, body: str) -> np.ndarray:
        return self.data.body(body).xpos.copy()

    def roof_screw_tightness(self) -> float:
        return self.roof_screw.tightness(self.model, self.data)

    def wheel_screw_tightness(self) -> float:
        return self.wheel_screw.tightness(self.model, self.data)

    def roof_installed(self) -> bool:
        return self.roof_snap.is_snapped(self)

    def tire_installed(self) -> bool:
        return self.tire_snap.is_snapped(self)

    def car_up_z(self) -> float:
        """The z component of the car body's up axis (1 upright, -1 upside down)."""
        return self.views.xmat[self._car_body, 8]

    def car_flipped_and_stable(self) -> bool:
        if not (self.car_up_z() <= -FLIPPED_COS and holder(self, "car_handle") is None):
            return False
        vel = np.empty(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_BODY,
                                 self._car_body, vel, 0)
        return (float(np.linalg.norm(vel[3:])) < REST_SPEED
                and float(np.linalg.norm(vel[:3])) < REST_ANG_SPEED)

    def roof_placed(self) -> bool:
        """The roof touches the car body with its seat site near the roof seat."""
        tol = PLACE_TOLERANCE.scaled(self.tolerance_scale)
        site, seat = self._site["roof_site"], self._site["roof_seat"]
        # the angle only once the position holds
        if site_distance(self.views, site, seat) > tol.pos or not tol.holds(
                *pose_error(self.data, site, seat)):
            return False
        return self._touching("roof", "car_body")

    def drill_on(self, head_site: str) -> bool:
        """The held drill's tip is on a screw head (trigger not needed)."""
        if self.drill.holder(self) is None:
            return False
        tol = DRILL_TOLERANCE.scaled(self.tolerance_scale)
        return drill_engaged(self.data, self._site["drill_tip"], self._site[head_site],
                             held=True, trigger=True, tolerance=tol.pos,
                             max_angle_deg=tol.angle_deg)

    def bit_touches(self, screw: str) -> bool:
        """Whether the drill's bit is in contact with a screw's head geom
        (``roof_screw``, ``wheel_screw``); the milestones do not ask for it
        (the class docstring says why)."""
        pair = {self._ids_bit, self._ids_screw[screw]}
        return any({int(c.geom1), int(c.geom2)} == pair
                   for c in self.data.contact[: self.data.ncon])

    def drill_holders(self) -> set[str]:
        active = self.views.eq_active
        return {side for side, eq in self._drill_grasps if active[eq]}

    def _touching(self, body_a: str, body_b: str) -> bool:
        a, b = self.model.body(body_a).id, self.model.body(body_b).id
        for c in self.data.contact[: self.data.ncon]:
            pair = {int(self.model.geom_bodyid[c.geom1]), int(self.model.geom_bodyid[c.geom2])}
            if pair == {a, b}:
                return True
        return False

    # ------------------------------------------------------------- task logic
    def _initialize_episode(self, options: dict[str, Any]) -> None:
        rng = self.np_random
        layout = {name: np.asarray(xy) + rng.uniform(-JITTER, JITTER, 2)
                  for name, xy in (("car", CAR_XY), ("roof", ROOF_XY), ("tire", TIRE_XY),
                                   ("dock", DOCK_XY))}
        self.model.body("drill_dock").pos[:2] = layout["dock"]
        set_free_pose(self.model, self.data, "car_body", (*layout["car"], TABLE_Z + CAR_HALF[2]))
        set_free_pose(self.model, self.data, "roof", (*layout["roof"], TABLE_Z + ROOF_HALF[2]))
        set_free_pose(self.model, self.data, "tire",
                      (*layout["tire"], TABLE_Z + TIRE_HALF_HEIGHT))
        set_free_pose(self.model, self.data, "drill",
                      (*layout["dock"], TABLE_Z + DOCK_HEIGHT + DRILL_HANDLE_HALF[2]))
        for side in ARM_NAMES:
            self.place_gripper(side, (*PARK[side], CRUISE_Z), tuple(NOMINAL_QUAT.tolist()))
        self.task_state = PupGoCarState(layout=layout)

    def _grasp_allowed(self, side: str, part: str) -> bool:
        if part == "drill":  # the other hand may hold it: a hand-off
            return self.holding(side) is None
        installed = (part == "roof" and self.roof_installed()) or (
            part == "tire" and self.tire_installed())
        return super()._grasp_allowed(side, part) and not installed

    def _after_control_step(self) -> None:
        self.roof_snap.update(self)
        self.tire_snap.update(self)
        drive_screws(self, self.drill, [self.roof_screw, self.wheel_screw])
        state = self.task_state
        tire_held = holder(self, "tire") is not None
        if state.tire_held and not tire_held and not self.tire_installed():
            state.failed_attempts += 1
            if state.failed_attempts >= MAX_WHEEL_ATTEMPTS and state.broken is None:
                state.broken = "the second wheel-assembly attempt failed (at most two)"
        state.tire_held = tire_held
        if state.broken is None and state.reached < len(MILESTONES) and self._milestone_holds(
                state.reached):
            state.reached += 1

    def _milestone_holds(self, k: int) -> bool:
        """Whether milestone ``k``'s condition holds now (see the Rubric)."""
        return bool(self._milestone_checks[MILESTONES[k][0]]())

    @functools.cached_property
    def _milestone_checks(self) -> dict[str, Callable[[], bool]]:
        """Each milestone's condition (see the Rubric), by name."""
        return {
            "pick_roof": lambda: holder(self, "roof") is not None,
            "place_roof": self.roof_placed,
            "insert_roof_screw": self.roof_installed,
            "pick_drill": lambda: bool(self.drill_holders()),
            "drill_on_roof_screw": lambda: self.drill_on("roof_screw_head"),
            "tighten_roof_screw": lambda: self.roof_screw.is_tight(self.model, self.data),
            "hand_drill_right": lambda: self.drill_holders() == {"right"},
            "flip_car": self.car_flipped_and_stable,
            "pick_tire": lambda: holder(self, "tire") is not None,
            "insert_tire": self.tire_installed,
            "pick_drill_again": lambda: bool(self.drill_holders()),
            "drill_on_wheel_screw": lambda: self.drill_on("wheel_screw_head"),
            "tighten_wheel_screw": lambda: self.wheel_screw.is_tight(self.model, self.data),
            "hand_drill_left": lambda: self.drill_holders() == {"left"},
        }

    def _rubric(self) -> RubricResult:
        key = (self.task_state.reached, self.task_state.broken)
        cached = self._rubric_cache.get(key)
        if cached is None:
            rubric = PrefixRubric(list(MILESTONES))
            for name, _ in MILESTONES[: key[0]]:
                rubric.reach(name)
            cached = self._rubric_cache[key] = rubric.result(self.stage_names, key[1])
        return cached

    def _object_poses(self, bodies: np.ndarray | None = None) -> np.ndarray:
        """The tracker's poses: positions rounded to ``POSE_RESOLUTION_M``,
        quaternion components to ``QUAT_RESOLUTION`` (then normalised)."""
        # np.rint and the row norm spelled out: what np.round(decimals=0) and
        # np.linalg.norm(axis=1) compute, without their per-call cost; the
        # position and the quaternion columns rounded in one pass
        poses = np.rint(super()._object_poses(bodies) / _RESOLUTION) * _RESOLUTION
        q = poses[:, 3:]
        poses[:, 3:] = q / np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
        return poses

    def _hidden(self) -> np.ndarray:
        roof, wheel = self.roof_screw_tightness(), self.wheel_screw_tightness()
        return np.array([roof, float(roof >= 1.0), wheel, float(wheel >= 1.0)])

    @property
    def instruction(self) -> str:
        return ("put the roof on the car and screw it tight, flip the car, then mount the "
                "tire and screw it tight")

    def undo_from(self, milestone: str) -> None:
        """Forget ``milestone`` and every one after it (a perturbation undid it)."""
        self.task_state.reached = min(self.task_state.reached, M[milestone])

    def wrong_branch(self, stage: str, start: dict[str, Any]) -> str | None:
        """The aliased decision is at a screw: keep drilling (not yet tight)
        or lift away (tight). A takeover at ``tighten_*_screw`` went the wrong
        way if the drill, still held, ended more than :data:`LIFTED_OFF` from
        the screw head before the screw was tight; one at ``hand_drill_*`` if
        the tip is still on the tight screw's head instead of handing over.
        A dropped drill, or a tip that never reached the head, is a motor
        failure."""
        screw = "roof" if "roof" in stage or stage == "hand_drill_right" else "wheel"
        head = f"{screw}_screw_head"
        if stage.startswith("tighten_"):
            away = float(np.linalg.norm(self.site_pos("drill_tip") - self.site_pos(head)))
            if self.drill_holders() and away > LIFTED_OFF:
                return f"lifted the drill {away * 100:.1f} cm off the {screw} screw before tight"
        elif stage.startswith("hand_drill_") and self.drill_on(head):
            return f"kept the drill on the tight {screw} screw instead of handing it over"
        return None

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> np.ndarray:
        """The scripted expert: a function of the state (the physics, the
        milestones reached and the last action applied, which carries the
        arms' velocities), so it takes over from anywhere. Each arm gets a
        plan (a mocap goal, grip, trigger, orientation) from the next
        milestone and what it holds; the plans become actions here, with
        the speed changing gradually (:meth:`_velocity`)."""
        if self.task_state.broken is not None or self.task_state.reached >= len(MILESTONES):
            return np.zeros(16, dtype=np.float32)
        n = self.task_state.reached
        return self._arms_action(self._left_plan(n), self._right_plan(n))

    def _upright(self, side: str) -> bool:
        return quat_angle(self.mocap_quat(side), NOMINAL_QUAT) < ANGLE_READY

    # --------------------------------------------------------- expert motions
    def route_ready(self, side: str, target: np.ndarray) -> bool:
        """A hand descends upright, or while it turns the car over by its handle."""
        return self._upright(side) or self.holding(side) == "car_handle"

    def _park(self, side: str) -> ArmPlan:
        grip = 1.0 if self.holding(side) is not None else -1.0
        return ArmPlan(np.array([*PARK[side], CRUISE_Z]), grip=grip)

    def _pick(self, side: str, point: np.ndarray) -> ArmPlan:
        """Open, come down around ``point`` (the grasp site's goal), close."""
        goal = point + np.array([0.0, 0.0, GRASP_DEPTH])
        p = self.mocap_pos(side)
        if float(np.linalg.norm(goal - p)) < 0.003 and self._upright(side):
            return ArmPlan(goal, grip=1.0)
        return ArmPlan(goal, grip=-1.0)

    def _place(self, side: str, site: str, target: np.ndarray,
               release: bool = True) -> ArmPlan:
        """Carry the held part so its ``site`` goes to ``target``; let go there."""
        delta = target - self.site_pos(site)
        goal = self.mocap_pos(side) + delta
        if release and float(np.linalg.norm(delta)) < 0.002:
            return ArmPlan(self.mocap_pos(side), grip=-1.0)
        return ArmPlan(goal, grip=1.0)

    def _drill_at(self, side: str, point: np.ndarray) -> ArmPlan:
        """Hold the drill with its centre at ``point``."""
        goal = self.mocap_pos(side) + point - self.body_pos("drill")
        return ArmPlan(goal, grip=1.0)

    def _drive(self, side: str, head_site: str) -> ArmPlan:
        """Tip onto the screw head, trigger until tight."""
        target = self.site_pos(head_site) + np.array([0.0, 0.0, 0.001])
        plan = self._place(side, "drill_tip", target, release=False)
        plan.trigger = float(np.linalg.norm(self.site_pos("drill_tip") - target)) < 0.004
        return plan

    def _dock_drill(self, side: str) -> ArmPlan:
        dock = self.task_state.layout["dock"]
        centre = np.array([*dock, TABLE_Z + DOCK_HEIGHT + DRILL_HANDLE_HALF[2] + 0.002])
        delta = centre - self.body_pos("drill")
        if float(np.linalg.norm(delta)) < 0.003:
            return ArmPlan(self.mocap_pos(side), grip=-1.0)
        return ArmPlan(self.mocap_pos(side) + delta, grip=1.0)

    def _drill_grip_point(self, side: str) -> np.ndarray:
        xmat = self.data.body("drill").xmat.reshape(3, 3)
        return self.body_pos("drill") + xmat @ DRILL_GRIP[side]

    def _handle_point(self) -> np.ndarray:
        return self.body_pos("car_handle") + np.array([0.0, 0.0, 0.005])

    def _left_plan(self, n: int) -> ArmPlan:
        held = self.holding("left")
        if n <= M["insert_roof_screw"]:
            return self._left_roof(held)
        if n <= M["tighten_roof_screw"]:
            if held == "drill":
                return self._drive("left", "roof_screw_head")
            if held is not None:
                return ArmPlan(self.mocap_pos("left"), grip=-1.0)
            if self.drill_holders():
                return self._park("left")
            return self._pick("left", self._drill_grip_point("left"))
        return self._left_after_roof(n, held)

    def _left_roof(self, held: str | None) -> ArmPlan:
        if held == "drill":
            return self._dock_drill("left")
        if held == "roof":
            return self._place("left", "roof_site", self.site_pos("roof_seat"),
                               release=self.roof_placed())
        return self._pick("left", self.body_pos("roof") + np.array([0, 0, 0.01]))

    def _left_after_roof(self, n: int, held: str | None) -> ArmPlan:
        if n == M["hand_drill_right"]:
            if held == "drill":
                if self.drill_holders() == {"left", "right"}:
                    return ArmPlan(self.mocap_pos("left"), grip=-1.0)
                return self._drill_at("left", HANDOFF)  # straight up off the screw first
            return self._park("left")
        if n == M["flip_car"]:
            return self._flip()
        if n == M["hand_drill_left"]:
            return self._receive("left")
        return self._retreat_from_car()

    def _right_plan(self, n: int) -> ArmPlan:
        held = self.holding("right")
        if n < M["hand_drill_right"]:
            if held == "drill":
                return self._dock_drill("right")
            if held is not None:
                return ArmPlan(self.mocap_pos("right"), grip=-1.0)
            return self._park("right")
        if n == M["hand_drill_right"]:
            return self._receive("right")
        if n <= M["insert_tire"]:
            return self._right_tire(n, held)
        return self._right_wheel(n, held)

    def _right_tire(self, n: int, held: str | None) -> ArmPlan:
        if held == "drill":
            if self.drill_holders() == {"left", "right"}:
                return ArmPlan(self.mocap_pos("right"), grip=1.0)
            return self._dock_drill("right")
        if held == "tire":
            return self._mount_tire(n)
        return self._pick("right", self.body_pos("tire") + np.array([0, 0, 0.01]))

    def _right_wheel(self, n: int, held: str | None) -> ArmPlan:
        if n <= M["tighten_wheel_screw"]:
            if held == "drill":
                return self._drive("right", "wheel_screw_head")
            if held is not None:
                return ArmPlan(self.mocap_pos("right"), grip=-1.0)
            return self._pick("right", self._drill_grip_point("right"))
        if held == "drill":
            if self.drill_holders() == {"left", "right"}:
                return ArmPlan(self.mocap_pos("right"), grip=-1.0)
            return self._drill_at("right", HANDOFF)
        return self._park("right")

    def _receive(self, side: str) -> ArmPlan:
        """Take the drill from the other hand once it is held at the hand-off point."""
        other = "right" if side == "left" else "left"
        if self.holding(side) == "drill":
            return ArmPlan(self.mocap_pos(side), grip=1.0)
        ready = (self.holding(other) == "drill"
                 and float(np.linalg.norm(self.body_pos("drill") - HANDOFF)) < 0.004)
        if not ready:
            return self._park(side)
        return self._pick(side, self._drill_grip_point(side))

    def _mount_tire(self, n: int) -> ArmPlan:
        """Carry the tire to the axle seat once the car is flipped, and let go there."""
        wait = np.array([*self.task_state.layout["tire"], CRUISE_Z])
        if n < M["insert_tire"] or self.holding("left") is not None or (
                self.mocap_pos("left")[0] > PARK["left"][0] + 0.1):
            return ArmPlan(wait, grip=1.0)
        return self._place("right", "tire_site", self.site_pos("tire_seat"))

    def _flip(self) -> ArmPlan:
        """Grasp the handle, lift, pitch the car over by half a turn, set it down."""
        held = self.holding("left")
        if held == "drill":
            if self.drill_holders() == {"left", "right"}:
                return ArmPlan(self.mocap_pos("left"), grip=-1.0)
            return self._dock_drill("left")
        if held != "car_handle":
            if self.car_up_z() < 0.0:
                return self._retreat_from_car()
            plan = self._pick("left", self._handle_point())
            plan.cruise = CRUISE_Z + 0.08  # over the right hand and the drill
            return plan
        p = self.mocap_pos("left")
        flipped = quat_mul(axis_quat((0, 1, 0), -np.pi), NOMINAL_QUAT)
        left_to_turn = quat_angle(self.mocap_quat("left"), flipped)
        if left_to_turn > np.radians(30):
            if p[2] < FLIP_LIFT_Z - 0.003 and self._upright(side="left"):
                return ArmPlan(np.array([p[0], p[1], FLIP_LIFT_Z]), grip=1.0, route=False)
            return ArmPlan(p, grip=1.0, turn=np.array([0.0, -FLIP_RATE, 0.0]), route=False)
        lowest = self._car_lowest_z()
        if left_to_turn > ANGLE_READY or (lowest > TABLE_Z + 0.006 and p[2] > (
                WORKSPACE_LOW[2] + self._hold_reach["left"] + 1e-4)):
            goal = p - np.array([0.0, 0.0, lowest - TABLE_Z - 0.004])
            goal[2] = max(goal[2], p[2] - 0.01)
            return ArmPlan(goal if left_to_turn <= ANGLE_READY else p, grip=1.0, quat=flipped,
                           route=False)
        return ArmPlan(p, grip=-1.0, quat=flipped, route=False)

    def _car_lowest_z(self) -> float:
        m, d = self.model, self.data
        car = m.body("car_body").id
        geoms = [g for g in range(m.ngeom)
                 if int(m.body_rootid[m.geom_bodyid[g]]) == car and m.geom_contype[g]]
        return float(min(d.geom_xpos[g, 2] - m.geom_rbound[g] for g in geoms))

    def _retreat_from_car(self) -> ArmPlan:
        """After the flip: slide off the handle (+x), rise, turn upright, park."""
        p = self.mocap_pos("left")
        if not self._upright("left"):
            handle = self.body_pos("car_handle")
            under = abs(p[0] - handle[0]) < HANDLE_HALF[0] + 0.025 and abs(
                p[1] - handle[1]) < 0.04 and p[2] < handle[2] + 0.02
            if under:
                return ArmPlan(p + np.array([0.03, 0.0, 0.0]), quat=self.mocap_quat("left"),
                               route=False)
            if p[2] < FLIP_LIFT_Z - 0.01:
                return ArmPlan(np.array([p[0], p[1], FLIP_LIFT_Z]),
                               quat=self.mocap_quat("left"), route=False)
            if quat_angle(self.mocap_quat("left"), NOMINAL_QUAT) > np.radians(30):
                return ArmPlan(p, turn=np.array([0.0, FLIP_RATE, 0.0]), route=False)
            return ArmPlan(p, route=False)
        return self._park("left")


# -------------------------------------------------------------- MJCF parts
def _free_box(root: mjcf.RootElement, name: str, half: tuple[float, float, float],
              pos: tuple[float, float, float], rgba: tuple[float, ...],
              mass: float) -> mjcf.Element:
    body = root.worldbody.add("body", name=name, pos=pos)
    body.add("freejoint", name=f"{name}_free")
    body.add("geom", name=name, type="box", size=half, rgba=rgba, mass=mass)
    body.add("site", name=f"{name}_site", pos=(0, 0, -half[2]), size=(0.003,))
    return body


def _add_car(root: mjcf.RootElement) -> None:
    """The car body, its rear handle (a child body the left hand grasps) and the seats."""
    car = _free_box(root, "car_body", CAR_HALF, (*CAR_XY, TABLE_Z + CAR_HALF[2]),
                    (0.2, 0.45, 0.85, 1), 0.4)
    car.add("site", name="roof_seat", pos=(0, 0, CAR_HALF[2]), size=(0.003,))
    car.add("geom", name="roof_seat_mark", type="box", size=(0.01, 0.01, 0.0005),
            pos=(0, 0, CAR_HALF[2]), rgba=(0.9, 0.8, 0.2, 1), contype=0, conaffinity=0)
    car.add("site", name="tire_seat", pos=TIRE_SEAT, quat=(0, 1, 0, 0), size=(0.003,))
    car.add("geom", name="axle", type="cylinder", size=(0.006, 0.0005), pos=TIRE_SEAT,
            rgba=(0.8, 0.8, 0.8, 1), contype=0, conaffinity=0)
    handle = car.add("body", name="car_handle", pos=HANDLE_POS)
    handle.add("geom", name="car_handle", type="box", size=HANDLE_HALF,
               rgba=(0.15, 0.3, 0.6, 1), mass=0.02)


def _add_drill(root: mjcf.RootElement) -> None:
    """The drill (handle bar, motor, chuck, bit; tip site with z along the bit)
    and its dock, two posts under the handle's ends."""
    dock = root.worldbody.add("body", name="drill_dock", pos=(*DOCK_XY, TABLE_Z))
    for k, sx in enumerate((-1.0, 1.0)):
        dock.add("geom", name=f"drill_dock_{k}", type="box", size=(0.004, 0.012, DOCK_HEIGHT / 2),
                 pos=(sx * DOCK_POST_X, 0, DOCK_HEIGHT / 2), rgba=(0.3, 0.3, 0.3, 1))
    body = root.worldbody.add(
        "body", name="drill", pos=(*DOCK_XY, TABLE_Z + DOCK_HEIGHT + DRILL_HANDLE_HALF[2]))
    body.add("freejoint", name="drill_free")
    body.add("geom", name="drill_handle", type="box", size=DRILL_HANDLE_HALF,
             rgba=(0.9, 0.55, 0.1, 1), mass=0.1)
    z = -DRILL_HANDLE_HALF[2] - DRILL_MOTOR_HALF[2]
    body.add("geom", name="drill_motor", type="box", size=DRILL_MOTOR_HALF, pos=(0, 0, z),
             rgba=(0.9, 0.55, 0.1, 1), mass=0.05)
    z -= DRILL_MOTOR_HALF[2] + DRILL_CHUCK[1]
    body.add("geom", name="drill_chuck", type="cylinder", size=DRILL_CHUCK, pos=(0, 0, z),
             rgba=(0.2, 0.2, 0.2, 1), mass=0.02)
    z -= DRILL_CHUCK[1] + DRILL_BIT[1]
    body.add("geom", name="drill_bit", type="cylinder", size=DRILL_BIT, pos=(0, 0, z),
             rgba=(0.7, 0.7, 0.75, 1), mass=0.005)
    body.add("site", name="drill_tip", pos=(0, 0, -DRILL_TIP_BELOW), quat=(0, 1, 0, 0),
             size=(0.002,))


# ------------------------------------------------------------ perturbations
def _remove(env: PupGoCarEnv, part: str, snap: SnapFit, screw_tightness: Any,
            first_undone: str, start_z: float) -> bool:
    if not snap.is_snapped(env) or (part == "roof" and env.car_up_z() < FLIPPED_COS):
        return False
    snap.release(env)
    screw_tightness(env.model, env.data, 0.0)
    set_free_pose(env.model, env.data, part, (*env.task_state.layout[part], start_z))
    mujoco.mj_forward(env.model, env.data)
    env.undo_from(first_undone)
    return True


def remove_roof(env: PupGoCarEnv) -> bool:
    """Unscrew the installed roof and put it back on its start spot."""
    return _remove(env, "roof", env.roof_snap, env.roof_screw.set_tightness, "place_roof",
                   TABLE_Z + ROOF_HALF[2])


def remove_tire(env: PupGoCarEnv) -> bool:
    """Unscrew the installed tire and put it back on its start spot."""
    return _remove(env, "tire", env.tire_snap, env.wheel_screw.set_tightness, "insert_tire",
                   TABLE_Z + TIRE_HALF_HEIGHT)


PupGoCarEnv.hooks = {
    "remove_roof": Hook(
        "remove_roof", remove_roof,
        PerturbationSchedule("remove_roof", after_stage="pick_drill", delay_s=1.0),
        "unscrews the installed roof and puts it back on its start spot",
    ),
    "remove_tire": Hook(
        "remove_tire", remove_tire,
        PerturbationSchedule("remove_tire", after_stage="pick_drill_again", delay_s=1.0),
        "unscrews the installed tire and puts it back on its start spot",
    ),
}

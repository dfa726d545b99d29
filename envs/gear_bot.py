"""GearBot-v1: the ten-event, five-minute assembly of the paper (DESIGN 3.3).

Sections, in order: the tables of geometry, layout, rubric events and
expert timings; `GearBotState` and `GearBotEnv` (build, physics accessors,
the ten events, the two-arm expert); the MJCF builders of chassis, feeder,
parts, head and remote; last, the wheel-removal perturbation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np
from dm_control import mjcf

from ltbench.core.types import ARM_NAMES, TaskSpec
from ltbench.envs.base import grasp_weld
from ltbench.envs.mechanics import SnapFit, Tolerance, add_weld, holder
from ltbench.envs.motion import ANGLE_READY, ArmPlan, Routing, ScriptedArmsEnv, Speeds
from ltbench.envs.parts import set_free_pose
from ltbench.envs.perturbation import Hook, PerturbationSchedule
from ltbench.envs.rubric import RubricResult
from ltbench.envs.scene import (
    PALM_HALF,
    TABLE_Z,
    axis_quat,
    quat_angle,
    quat_mul,
)
from ltbench.envs.specs import GEAR_BOT

# ------------------------------------------------------------------ geometry
CHASSIS_HALF = (0.09, 0.05, 0.065)
"""Half sizes of the chassis with its rims (x along it, y across, z through
its two faces). It lies on the table on one rim, its centre ``REST_Z`` up."""
FACE_Z = 0.035
"""The two faces (side A at +z, side B at -z of the chassis frame) lie this
far from the centre; a rim 3 cm high runs round each, so a face's parts sit
in a recess and the chassis rests on its rim whatever is mounted below."""
RIM_WALL = 0.005
HANDLE_HALF = (0.03, 0.01, 0.01)
"""The handle sticks out of the chassis's +x end on its long axis (the flip
axis), so a flip maps it onto itself."""
REST_Z = TABLE_Z + CHASSIS_HALF[2]
"""Height of the chassis's centre while it rests on a rim."""
SOCKET_X = {"gear": 0.0, "wheel_1": -0.06, "wheel_2": 0.06}
"""Where the gear shaft and the two wheel axles stand on each face (chassis x)."""
GEAR_RADIUS, WHEEL_RADIUS, PART_HALF_HEIGHT = 0.022, 0.02, 0.012
GEAR_TEETH = 12
SYMMETRY = {"gear": GEAR_TEETH, "wheel": 36, "head": 4}
"""Each part's rotational symmetry about its axis (a snap-fit checks its
angle modulo this)."""
FACES = ("bottom", "top")
"""Gears, wheels and the head go on either flat face down (a part has an
insertion site on each face); a gear seats the head on whichever face is up."""
HEAD_HALF = 0.02
"""The red head is a cube of this half size; it goes on top of the upper gear."""
REMOTE_HALF = (0.045, 0.03, 0.012)
STICK_LENGTH = 0.032
"""From the joystick's hinge (on the remote's top face) to its knob's centre."""
STICK_X = 0.02
"""The joystick stands this far along +x from the remote's centre, leaving
the remote's -x half free for a hand to hold it by."""
KNOB_RADIUS = 0.008
JOYSTICK_RANGE_DEG = 35.0
FEEDER_HALF = (0.08, 0.08, 0.06)
"""Outer half sizes of the feeder's closed housing; its parts wait inside."""
SPOT_HALF = (0.035, 0.035, 0.004)
"""The plate in front of the housing where the feeder presents a part."""

# ------------------------------------------------------------------- layout
CHASSIS_XY = (0.0, 0.10)
FEEDER_XY = (-0.32, 0.17)
SPOT_XY = (-0.32, 0.0)
HEAD_XY = (0.5, -0.34)
"""The head lies front right, beyond the right hand's park, so that after the
last wheel the right hand sets off the opposite way to a flip's."""
REMOTE_XY = (-0.16, -0.2)
JITTER = 0.015
"""The chassis, head and remote start within this much (x and y) of their spots."""
CRUISE_Z = TABLE_Z + 0.26
"""Palm height at which the expert travels."""
PARK = {"left": (-0.42, -0.25), "right": (0.45, -0.25)}
PART_ORDER = ("gear_1", "wheel_1", "wheel_2", "gear_2", "wheel_3", "wheel_4")
"""The feeder's contents, in the order it presents them."""
STORAGE_SLOTS = tuple((x, y) for y in (-0.045, 0.0, 0.045) for x in (-0.025, 0.025))
"""Where the parts wait in the housing (housing frame); they never touch."""

# ------------------------------------------------------------------ rubric
EVENTS = ("flip_1", "gear_a", "wheel_a1", "wheel_a2", "flip_2", "gear_b", "wheel_b1",
          "wheel_b2", "head", "remote")
EVENT_INDEX = {name: k for k, name in enumerate(EVENTS)}
EVENT_VALUE = 0.1
SNAP_TOLERANCE = Tolerance(pos=0.005, angle_deg=10.0)
"""A gear, wheel or the head snaps in when let go within 5 mm and 10 degrees."""
FLAT_TOLERANCE_DEG = 10.0
"""A side is up when its normal is within this of straight up."""
REST_SPEED, REST_ANG_SPEED = 0.02, 0.3
"""A flip counts once the chassis lies still (m/s, rad/s), let go."""
MOVED = 0.02
"""A part (the head) this far (m) from where a takeover found it was moved
(:meth:`GearBotEnv.wrong_branch`)."""
JOYSTICK_ON_DEG = 20.0
"""The joystick drives the bot while pushed at least this far."""
REMOTE_LIFTED = 0.01
"""The remote is picked up while a hand holds it with its bottom at least
this far (m) above the table."""
DRIVE_DISTANCE = 0.08
"""The remote is used successfully once the bot has driven this far in one push."""
DRIVE_SPEED = 0.05
"""The bot's speed (m/s, along -x) while the joystick is pushed."""
DRIVE_FORCE = 4.0
DRIVE_GAIN = 150.0
"""The bot's motor is an actuator on the chassis's free joint: while it is on,
a horizontal force of ``DRIVE_GAIN * (v_target - v)`` newtons, at most
``DRIVE_FORCE`` (the wheels are not simulated as rolling contacts; the
chassis slides on its rim, friction 0.2)."""
PUSH_ANGLE_DEG = 27.0
"""The expert pushes the joystick this far and holds it there."""
POSE_RESOLUTION_M = 0.001
QUAT_RESOLUTION = 0.001
"""Poses are observed at a tracker's resolution (as in Pup Go Car), so a
resting part's sub-micrometre creep does not tell the time."""
_RESOLUTION = np.array([POSE_RESOLUTION_M] * 3 + [QUAT_RESOLUTION] * 4)
"""The resolution of each column of a pose (position, quaternion)."""
SPOT_CLEAR = 0.05
"""The spot is clear when no loose part is within this (x and y) of it."""

# ------------------------------------------------------------------ expert
FAST = 0.036
"""The expert's travelling speed (m/s): a careful pace, as a real robot
assembling small parts, so the episode lasts about five minutes."""
START_SPEED = 0.01
ACCEL = 0.06
DECEL = 0.16
CORNER_SPEED = 0.02
"""Speeds (m/s) and accelerations (m/s^2) of the expert's motions: a motion
from rest starts at ``START_SPEED`` and speeds up by at most ``ACCEL``; it
brakes at ``DECEL`` so as to arrive at rest; route corners are taken at
``CORNER_SPEED`` (see Pup Go Car's expert, which this one follows)."""
SPEEDS = Speeds(FAST, START_SPEED, ACCEL, DECEL)
GRASP_DEPTH = PALM_HALF[2] + 0.03
"""The grasp site's depth below the palm's centre."""
GRASP_ABOVE_CENTRE = 0.01
"""Parts are grasped this far above their centre (the fingertips clear the face)."""
PICK_GRIP = -0.3
"""The grip at which the expert opens to pick or release a part: 5.2 cm
between the fingers, narrow enough to fit in a face's recess."""
XY_READY, XY_CORRECT = 0.003, 0.015
LIFT = 0.035
"""How far the right hand lifts the chassis before turning it over."""
HANDLE_PRE = 0.05
"""The right hand lines up this far beyond the handle's end before sliding on."""
FLIP_RATE = 0.6
"""The turn rate (units of ``MAX_ANG_SPEED``) while turning the chassis over."""
ALIGN_DEADBAND = math.radians(3.0)
"""A held part within this of its socket's orientation, in a hand in its
usual orientation, is not turned (the snap-fit allows 10 degrees), so that
micro-radian differences between the sockets of the two sides do not show
in the hand's pose."""
PUSH_BACK = 0.045
"""The left hand starts its push on the joystick this far behind the stick (-y)."""
PUSH_TRAVEL = 0.04
PUSH_SPEED = 0.01
"""The speed (m/s) of the push, so that it stops close to ``PUSH_ANGLE_DEG``."""
REMOTE_GRASP_X = -0.015
"""The right hand holds the remote this far along x from its centre: the
palm (3 cm across x) clear of the stick's knob."""
REMOTE_LIFT = 0.05
"""How far the right hand lifts the remote before the left pushes the joystick
(above the lowest a hand holding it may go: the framework keeps a held
part's bounding sphere, 5.5 cm for the remote, off the table)."""
REMOTE_GRIP = -1.0
"""Fully open (8 cm) to come down around the remote (6 cm across)."""


NOMINAL_QUAT = axis_quat((0, 0, 1), math.pi / 2)
"""Fingers down, closing along y."""
HANDLE_QUAT = axis_quat((0, 1, 0), math.pi / 2)
"""Fingers pointing -x (towards the chassis), closing vertically on the handle."""
FLIPPED_QUAT = quat_mul(axis_quat((1, 0, 0), math.pi), HANDLE_QUAT)
"""``HANDLE_QUAT`` rolled half a turn about x: the chassis turned over."""
_FLIP = axis_quat((1, 0, 0), math.pi)
SIDES = ("a", "b")
SOCKETS = tuple(f"{side}_{slot}" for side in SIDES for slot in SOCKET_X)
GEARS = ("gear_1", "gear_2")
WHEELS = ("wheel_1", "wheel_2", "wheel_3", "wheel_4")
PARTS = GEARS + WHEELS
ROLES = ("chassis", "head", "remote", "joystick", "gear", "wheel", "top_gear",
         "top_wheel_1", "top_wheel_2")
"""The ``objects`` rows. Each is a role that different bodies fill over an
episode (see the class docstring), so the rows say what a camera sees, not
which of two identical parts it is."""


def part_type(part: str) -> str:
    return "gear" if part.startswith("gear") else "wheel"


def socket_type(socket: str) -> str:
    return "gear" if socket.endswith("gear") else "wheel"


def reduce_flip(quat: np.ndarray) -> np.ndarray:
    """The chassis's orientation modulo its symmetry (half a turn about its
    own x axis): of ``q`` and ``q * Rx(pi)``, the one nearer the identity,
    with ``w >= 0``."""
    other = quat_mul(quat, _FLIP)
    q = quat if abs(quat[0]) >= abs(other[0]) else other
    return q if q[0] >= 0 else -q


@dataclass
class GearBotState:
    """Everything Gear Bot keeps per episode, besides the simulator."""

    layout: dict[str, np.ndarray] = field(default_factory=dict)
    reached: int = 0
    """How many events, from the first, have been reached (in order): the
    stage, which the expert, the audit, the probe and takeovers follow."""
    credited: set[str] = field(default_factory=set)
    """The events the score credits, in any order (the Rubric)."""
    queue: list[str] = field(default_factory=list)
    """The parts still in the feeder, the next one first."""
    installed: dict[str, str] = field(default_factory=dict)
    """Socket -> part snapped onto it."""
    head_on: str | None = None
    """The gear the head sits on, or ``None``."""
    drive_start_x: float | None = None
    """The chassis's x when the joystick was pushed on (``None`` while off)."""
    last_action: np.ndarray = field(default_factory=lambda: np.zeros(16))
    """The last action applied (clipped): the expert reads the arms'
    velocities from it, so it speeds up and slows down smoothly."""


class GearBotEnv(ScriptedArmsEnv):
    """Assemble the toy "Gear Bot" and drive it with its remote.

    ## Description
    A bimanual tabletop (DESIGN 3.1) with a chassis (18 x 10 cm, 13 cm
    through its two faces), a parts feeder, a red head and a remote with a
    joystick. The chassis is symmetric: each face (side A, side B) carries a
    gear shaft in the middle and two wheel axles near the ends, inside a
    rim 3 cm high, and a handle sticks out of its +x end on its long axis.
    It lies on the table on one rim, side A down. The right hand takes the
    handle from the side (fingers pointing at the chassis), lifts the
    chassis 3.5 cm, rolls it half a turn about its long axis and sets it
    down (flip 1: side A up; nothing is teleported). The feeder, a closed
    housing with a plate in front, presents one part at a time on the
    plate: a gear, then two wheels for the side that is up; the left hand
    mounts each (gear on the shaft, wheels on the -x, then the +x axle),
    where it snaps in. The right hand flips the chassis again (flip 2:
    side B up), the left mounts a gear and two wheels on side B, the right
    puts the head on the upper gear, and the left pushes the joystick: the
    bot drives along -x on the table.

    The feeder presents its next part when its plate is clear, the chassis
    lies still with a free socket of that part's kind on the upper face,
    and no loose part of that kind is about (the part appears on the plate;
    the feeder's mechanism is not simulated). It shows nothing of how many
    parts remain: they wait inside the housing, which no camera sees into.

    ## Action Space
    The framework's 16-dimensional action (``ltbench.envs.base``).

    ## Observation Space
    The framework's observation. ``objects`` rows, in order, each a role
    filled by whichever body plays it: ``chassis`` (its orientation modulo
    half a turn about its long axis, the nearer the identity), ``head``,
    ``remote``, ``joystick`` (the stick, tilting as it is pushed), ``gear``
    (the gear that is neither in the feeder nor mounted: on the plate, in a
    hand, on the table), ``wheel`` (likewise; the one nearest the plate if
    several), ``top_gear``, ``top_wheel_1``, ``top_wheel_2`` (the parts
    mounted on the upper face's shaft, -x axle, +x axle). Empty roles and
    parts no camera sees report zeros with ``visible = 0``; the parts on
    the lower face have no row (the rim and the table hide them from every
    camera). Poses are a tracker's: positions rounded to 1 mm, quaternion
    components to 0.001 (then normalised). ``hidden`` (privileged): one
    flag per event done (``EVENTS``), ``side_a_up`` and
    ``feeder_remaining`` (the parts left in the feeder, over six).
    Instruction: ``"flip the chassis, mount a gear and two wheels, flip it,
    mount a gear and two wheels, add the head, drive it with the remote"``.

    ## Rubric
    Ten events, +0.1 each, added up as the paper scores them: each counts
    once it happens, in any order, so a skipped event costs only its own
    0.1. ``flip_1`` (side A up within
    10 degrees, the handle let go, the chassis slower than 2 cm/s and
    0.3 rad/s), ``gear_a`` (a gear snapped on side A's shaft: let go within
    5 mm and 10 degrees of it), ``wheel_a1``, ``wheel_a2`` (one, then two
    wheels snapped on side A's axles), ``flip_2`` (side B up, likewise),
    ``gear_b``, ``wheel_b1``, ``wheel_b2``, ``head`` (the head snapped on a
    gear's top: 5 mm, 10 degrees) and ``remote`` (the remote picked up, held
    with its bottom at least 1 cm above the table, while the joystick is
    pushed at least 20 degrees and the bot drives 8 cm in that push). Where
    ltbench reads the paper's "+0.1 for each chassis flip": the chassis
    starts side B up, so ``flip_2`` (side B up again) counts only after
    ``flip_1``. The parts (``rubric/<event>``) are 0.1 for each event
    credited and add up to the score; a perturbation that takes a wheel off
    takes that wheel's 0.1 back. The stage (``info["stage"]``, which
    ``until_stage``, the audit, the probe and takeovers follow) is apart
    from the score: the events reached in order, at most one per control
    step, each only after the one before it. Success is all ten credited.
    Tolerances scale with ``tolerance_scale`` (the joystick's and the lift's
    thresholds divide by it).

    ## Aliasing
    The sides look alike. Right after flip 2 the scene is as right after
    flip 1: the chassis lies on its rim (its height does not depend on what
    is mounted below, and its orientation is reported modulo the flip), the
    upper face is empty, the parts of side A are under it and unseen, and
    the feeder presents a gear on the same spot. So the stages ``gear_a``
    and ``gear_b`` are the stage probe's first aliased pair. Right after
    wheel B2 the scene is as right after wheel A2 (a full upper face, an
    empty plate, arms alike), but the expert flips the chassis after A2 and
    fetches the head after B2: the audit's aliased decision points, the
    probe's pair (``flip_2``, ``head``). The episode's start also looks
    like the moments after the flips (an empty upper face, a gear on the
    plate); the expert flips first. ``hidden`` (the events done, which side
    is up, the feeder's count) tells them all apart. The expert moves
    smoothly (as Pup Go Car's: gradual speed-ups, braking to rest, slow
    corners), so that nothing else aliases; it sets the chassis down level
    on its spot from the grasp's relative pose, retreats along the handle's
    axis and leaves a held part that is within 3 degrees of its socket
    unturned, so that the chassis's load (heavier after flip 2) and the
    sockets' micro-radian differences do not show in the hands' poses.
    Measured by the audit at 30 Hz over seeds 0-9 (on v0, and again on v1
    with the same figures): 155 aliased decision
    points without ``hidden`` (stage pairs ``flip_2|head`` 30, the moment
    after the last wheel, and ``wheel_a2|wheel_b2`` 125, the last steps of
    that wheel's placement, whose half-second chunks reach past it), and
    none with it. The stage probe (12 training, 6 test episodes at 30 Hz):
    0.55 plain, 1.00 with ``hidden``, 1.00 with the planted leak (the
    chassis's z lowered 2 mm) for (``gear_a``, ``gear_b``); 0.50, 1.00 and
    0.50 for (``flip_2``, ``head``), whose aliased points are only the two
    steps after the last wheel (12 test points), too few for the leak.

    ## Starting State
    From ``np_random``: the chassis (side A down, long axis along x), the
    head and the remote each within 1.5 cm (x and y) of their spots; the
    feeder (back left) holds gear, wheel, wheel, gear, wheel, wheel and
    presents the first gear; the grippers parked 26 cm above the table on
    either side, fingers down.

    ## Episode End
    Success after ``remote``. The time limit (450 s of simulated time, at
    every control rate) truncates. The expert needs about five minutes (9050 to 9309
    control steps at 30 Hz over seeds 0-19, 302 to 310 s; v0, whose remote
    stayed on the table, 8841 to 9087).

    ## Perturbations
    ``remove_wheel``: a hand takes the last wheel mounted on the upper face
    off and returns it into the feeder (it will be presented again); it
    undoes that wheel's event and every one after it (only while a wheel is
    mounted on the upper face; otherwise nothing happens). Default: 1 s
    after stage ``wheel_a2`` begins (wheel A1 is on). Each firing is
    recorded in ``info["fired"]`` with whether the score climbed back to
    its value before the firing (recovered).

    ## Arguments
    Those of ``LtbenchEnv`` (``obs_mode``, ``control_hz``,
    ``tolerance_scale``, ``image_size``, ``perturbations``); one mode,
    ``language``, and one configuration.

    ## Version History
    - v1: the paper's rubric (+0.1 per event in any order; ``flip_2`` only
      after ``flip_1``); the remote must be held up while the joystick
      drives the bot. The stage stays the in-order progress.
    - v0: the longest in-order prefix of events scored (no longer registered).
    """

    task: ClassVar[TaskSpec] = GEAR_BOT
    arena: ClassVar[str] = "gear_bot"
    park: ClassVar[dict[str, tuple[float, float]]] = PARK
    speeds: ClassVar[Speeds] = SPEEDS
    routing: ClassVar[Routing] = Routing(CRUISE_Z, XY_READY, XY_CORRECT, CORNER_SPEED)
    nominal_quat: ClassVar[np.ndarray] = NOMINAL_QUAT
    turn_limit: ClassVar[str] = "scale"
    """The hand turns about its axis while a part is held askew: one axis, scaled."""
    task_id: ClassVar[str] = GEAR_BOT.id
    object_names: ClassVar[tuple[str, ...]] = ROLES
    stage_names: ClassVar[tuple[str, ...]] = (*EVENTS, "done")
    hidden_names: ClassVar[tuple[str, ...]] = (*EVENTS, "side_a_up", "feeder_remaining")
    graspable: ClassVar[tuple[str, ...]] = (*PARTS, "head", "chassis_handle", "remote")
    aliased_stage_pairs: ClassVar[tuple[tuple[str, str], ...]] = (
        ("gear_a", "gear_b"), ("flip_2", "head"),
    )
    leak_object: ClassVar[tuple[str, int]] = ("chassis", 2)
    """The coordinate the stage probe's planted-leak control offsets (the chassis's z)."""
    task_state: GearBotState
    _rubric_cache: ClassVar[dict[tuple[int, frozenset[str]], RubricResult]] = {}

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        # The framework resolves each row of ``objects`` to one fixed body.
        # Gear Bot's rows are roles that different bodies fill, so the
        # framework is handed a stand-in (the chassis) for every row while it
        # builds, and the rows' bodies come from :meth:`_observed_bodies`.
        self.object_names = ("chassis",) * len(ROLES)  # type: ignore[misc]
        try:
            super().__init__(render_mode, **kwargs)
        finally:
            del self.object_names
        m = self.model
        self._body = {name: m.body(name).id for name in (*PARTS, "chassis", "head", "remote",
                                                          "joystick", "chassis_handle")}
        self._chassis_dof = int(m.jnt_dofadr[m.joint("chassis_free").id])
        self._socket_site = {socket: m.site(f"socket_{socket}").id for socket in SOCKETS}
        self._joystick_qpos = int(m.jnt_qposadr[m.joint("joystick_hinge").id])
        self._drive_actuator = m.actuator("drive").id
        # Each part goes on either face down: one snap-fit per face, on one weld.
        self._snaps = {
            (part, socket): tuple(
                SnapFit(f"{part}_{face}", f"socket_{socket}", f"{part}_on_{socket}",
                        SNAP_TOLERANCE, symmetry=SYMMETRY[part_type(part)])
                for face in FACES)
            for part in PARTS for socket in SOCKETS if part_type(part) == socket_type(socket)}
        self._head_snaps = {
            gear: tuple(SnapFit(f"head_{face}", f"{gear}_seat_{seat}", f"head_on_{gear}",
                                SNAP_TOLERANCE, symmetry=SYMMETRY["head"])
                        for face in FACES for seat in FACES)
            for gear in GEARS}

    # ------------------------------------------------------------------ build
    def _add_parts(self, root: mjcf.RootElement) -> None:
        _add_chassis(root)
        _add_feeder(root)
        for k, part in enumerate(PARTS):
            _add_part(root, part, k)
        _add_head(root)
        _add_remote(root)

    def _add_welds(self, root: mjcf.RootElement) -> None:
        for part in PARTS:
            add_weld(root, f"{part}_stored", "feeder", part)
            for socket in SOCKETS:
                if part_type(part) == socket_type(socket):
                    add_weld(root, f"{part}_on_{socket}", "chassis", part)
        for gear in GEARS:
            add_weld(root, f"head_on_{gear}", gear, "head")

    # ------------------------------------------------------------- accessors
    def site_pos(self, site: str) -> np.ndarray:
        return self.data.site(site).xpos.copy()

    def body_pos(self, body: str) -> np.ndarray:
        return self.data.xpos[self._body[body]].copy()

    def chassis_up_z(self) -> float:
        """The z component of side A's normal (1: side A up, -1: side B up)."""
        return self.views.xmat[self._body["chassis"], 8]

    def side_up(self) -> str | None:
        """The side that faces up within ``FLAT_TOLERANCE_DEG``, or ``None``."""
        cos = math.cos(math.radians(min(FLAT_TOLERANCE_DEG * self.tolerance_scale, 80.0)))
        up = self.chassis_up_z()
        return "a" if up >= cos else "b" if up <= -cos else None

    def upper_side(self) -> str:
        """The side whose normal points more upwards (the one a camera above sees)."""
        return "a" if self.chassis_up_z() >= 0 else "b"

    def chassis_at_rest(self) -> bool:
        """Let go (the handle not held) and slower than the rest speeds."""
        if holder(self, "chassis_handle") is not None:
            return False
        qvel, i = self.views.qvel, self._chassis_dof
        vx, vy, vz, wx, wy, wz = (qvel[i], qvel[i + 1], qvel[i + 2], qvel[i + 3], qvel[i + 4],
                                  qvel[i + 5])
        return (math.sqrt(vx * vx + vy * vy + vz * vz) < REST_SPEED
                and math.sqrt(wx * wx + wy * wy + wz * wz) < REST_ANG_SPEED)

    def part_on(self, socket: str) -> str | None:
        """The part snapped onto a socket (``"a_gear"``, ``"b_wheel_1"``...), or ``None``."""
        return self.task_state.installed.get(socket)

    def wheels_on(self, side: str) -> int:
        return sum(self.part_on(f"{side}_{slot}") is not None for slot in ("wheel_1", "wheel_2"))

    def gear_seat(self, gear: str) -> str:
        """The site on the gear's upper face where the head goes."""
        up = float(self.data.xmat[self._body[gear], 8])
        return f"{gear}_seat_{'top' if up >= 0 else 'bottom'}"

    def head_installed(self) -> bool:
        return self.task_state.head_on is not None

    def loose_parts(self, kind: str | None = None) -> list[str]:
        """Gears and wheels neither in the feeder nor mounted (of ``kind``)."""
        state = self.task_state
        mounted = set(state.installed.values())
        return [p for p in PARTS if p not in state.queue and p not in mounted
                and (kind is None or part_type(p) == kind)]

    def feeder_remaining(self) -> int:
        return len(self.task_state.queue)

    def joystick_angle_deg(self) -> float:
        """How far the joystick is pushed (degrees; positive towards +y)."""
        return -math.degrees(float(self.data.qpos[self._joystick_qpos]))

    def joystick_on(self) -> bool:
        return self.joystick_angle_deg() >= JOYSTICK_ON_DEG / self.tolerance_scale

    def remote_lifted(self) -> bool:
        """Held by a hand, its bottom at least :data:`REMOTE_LIFTED` above the table."""
        bottom = float(self.data.xpos[self._body["remote"], 2]) - REMOTE_HALF[2] - TABLE_Z
        return (holder(self, "remote") is not None
                and bottom >= REMOTE_LIFTED / self.tolerance_scale)

    def drive_distance(self) -> float:
        """How far the bot has driven since the joystick was last pushed on (m)."""
        start = self.task_state.drive_start_x
        return 0.0 if start is None else abs(float(self.body_pos("chassis")[0]) - start)

    def spot_clear(self) -> bool:
        sx, sy = self.task_state.layout["spot"].tolist()
        xpos = self.views.xpos
        for part in self.loose_parts():
            b = self._body[part]
            if abs(xpos[b, 0] - sx) < SPOT_CLEAR and abs(xpos[b, 1] - sy) < SPOT_CLEAR:
                return False
        return True

    def free_socket(self, side: str, kind: str) -> str | None:
        """The first free socket of ``kind`` on ``side`` (the -x axle before the +x one)."""
        for slot in SOCKET_X:
            socket = f"{side}_{slot}"
            if socket_type(socket) == kind and self.part_on(socket) is None:
                return socket
        return None

    # ------------------------------------------------------------- task logic
    def _initialize_episode(self, options: dict[str, Any]) -> None:
        rng = self.np_random
        layout = {name: np.asarray(xy) + rng.uniform(-JITTER, JITTER, 2)
                  for name, xy in (("chassis", CHASSIS_XY), ("head", HEAD_XY),
                                   ("remote", REMOTE_XY))}
        layout["spot"] = np.asarray(SPOT_XY, dtype=float)
        m, d = self.model, self.data
        set_free_pose(m, d, "chassis", (*layout["chassis"], REST_Z), _FLIP)  # side A down
        set_free_pose(m, d, "head", (*layout["head"], TABLE_Z + HEAD_HALF))
        set_free_pose(m, d, "remote", (*layout["remote"], TABLE_Z + REMOTE_HALF[2]))
        for k, part in enumerate(PART_ORDER):
            set_free_pose(m, d, part, _storage_pos(k))
            self.welds.activate_at(f"{part}_stored", _storage_relpos(k), (1, 0, 0, 0))
        for side in ARM_NAMES:
            self.place_gripper(side, (*PARK[side], CRUISE_Z), tuple(NOMINAL_QUAT.tolist()))
        self.task_state = GearBotState(layout=layout, queue=list(PART_ORDER))

    def _after_reset(self) -> None:
        self._run_feeder()

    def _grasp_allowed(self, side: str, part: str) -> bool:
        state = self.task_state
        if part in state.queue or part in state.installed.values():
            return False
        if part == "head" and self.head_installed():
            return False
        return super()._grasp_allowed(side, part)

    def _after_control_step(self) -> None:
        self._snap_parts()
        self._run_feeder()
        self._drive()
        state = self.task_state
        if state.reached < len(EVENTS) and self._event_holds(state.reached):
            state.reached += 1
        for k, name in enumerate(EVENTS):
            if name not in state.credited and (name != "flip_2" or "flip_1" in state.credited) \
                    and (k < state.reached or self._event_holds(k)):
                state.credited.add(name)

    def _snap_parts(self) -> None:
        """Snap each loose, let-go part onto a free socket of its kind within
        tolerance, and the head onto a gear's top."""
        state = self.task_state
        reach = SNAP_TOLERANCE.pos * self.tolerance_scale * 1.5
        xpos, site_xpos = self.views.xpos, self.views.site_xpos
        for part in self.loose_parts():
            if holder(self, part) is not None:
                continue
            b = self._body[part]
            for socket in SOCKETS:
                if socket_type(socket) != part_type(part) or socket in state.installed:
                    continue
                site = self._socket_site[socket]
                dx = xpos[b, 0] - site_xpos[site, 0]
                dy = xpos[b, 1] - site_xpos[site, 1]
                dz = xpos[b, 2] - site_xpos[site, 2]
                if math.sqrt(dx * dx + dy * dy + dz * dz) > PART_HALF_HEIGHT + reach:
                    continue
                if any(snap.update(self) for snap in self._snaps[(part, socket)]):
                    state.installed[socket] = part
                    break
        if state.head_on is None and holder(self, "head") is None:
            for gear in GEARS:
                if gear in state.installed.values() and any(
                        snap.update(self) for snap in self._head_snaps[gear]):
                    state.head_on = gear
                    break

    def _run_feeder(self) -> None:
        """Present the next part on the plate when it is wanted (class docstring)."""
        state = self.task_state
        if not state.queue or not self.spot_clear():
            return
        side = self.side_up()
        kind = part_type(state.queue[0])
        if (side is None or not self.chassis_at_rest() or self.free_socket(side, kind) is None
                or self.loose_parts(kind)):
            return
        part = state.queue.pop(0)
        self.welds.deactivate(f"{part}_stored")
        spot = state.layout["spot"]
        set_free_pose(self.model, self.data, part,
                      (spot[0], spot[1], TABLE_Z + 2 * SPOT_HALF[2] + PART_HALF_HEIGHT + 0.0005))
        mujoco.mj_kinematics(self.model, self.data)

    def _drive(self) -> None:
        """The bot's motor: while the joystick is pushed on, a horizontal force
        drives the chassis along -x at ``DRIVE_SPEED``."""
        state = self.task_state
        on = self.joystick_on()
        self.data.ctrl[self._drive_actuator] = 1.0 if on else 0.0
        if not on:
            state.drive_start_x = None
        elif state.drive_start_x is None:
            state.drive_start_x = float(self.body_pos("chassis")[0])

    def _event_holds(self, k: int) -> bool:
        """Whether event ``k``'s condition holds now (see the Rubric)."""
        name = EVENTS[k]
        if name.startswith("flip"):
            return self.side_up() == ("a" if name == "flip_1" else "b") and self.chassis_at_rest()
        if name.startswith("gear"):
            return self.part_on(f"{name[-1]}_gear") is not None
        if name.startswith("wheel"):
            return self.wheels_on(name[-2]) >= int(name[-1])
        if name == "head":
            return self.head_installed()
        return (self.joystick_on() and self.drive_distance() >= DRIVE_DISTANCE
                and self.remote_lifted())  # the cheap reads first: checked every step

    def _rubric(self) -> RubricResult:
        state = self.task_state
        key = (state.reached, frozenset(state.credited))
        cached = self._rubric_cache.get(key)
        if cached is None:
            parts = {name: EVENT_VALUE if name in state.credited else 0.0 for name in EVENTS}
            stage = min(state.reached, len(self.stage_names) - 1)
            cached = self._rubric_cache[key] = RubricResult(
                score=round(EVENT_VALUE * len(state.credited), 10), parts=parts, stage=stage,
                stage_name=self.stage_names[stage], success=len(state.credited) == len(EVENTS))
        return cached

    def _role_bodies(self) -> list[int]:
        """The body filling each row of ``objects`` (0 for an empty role)."""
        state, b = self.task_state, self._body
        rows = [b["chassis"], b["head"], b["remote"], b["joystick"]]
        if state is None:
            return rows + [0] * 5
        sx, sy = state.layout["spot"].tolist()
        xpos = self.views.xpos

        def from_spot(part: str) -> float:  # squared, as np.sum((xy - spot) ** 2) adds it
            dx, dy = xpos[b[part], 0] - sx, xpos[b[part], 1] - sy
            return dx * dx + dy * dy

        for kind in ("gear", "wheel"):
            loose = self.loose_parts(kind)
            rows.append(b[min(loose, key=from_spot)] if loose else 0)
        side = self.upper_side()
        for slot in SOCKET_X:
            part = self.part_on(f"{side}_{slot}")
            rows.append(b[part] if part is not None else 0)
        return rows

    def _observed_bodies(self) -> np.ndarray:
        return np.array(self._role_bodies(), dtype=np.intp)

    def _object_poses(self, bodies: np.ndarray | None = None) -> np.ndarray:
        """The tracker's poses of the rows (the chassis's modulo its flip)."""
        poses = super()._object_poses(bodies)
        poses[0, 3:] = reduce_flip(poses[0, 3:])
        # np.rint and the row norm spelled out: what np.round(decimals=0) and
        # np.linalg.norm(axis=1) compute, without their per-call cost; the
        # position and the quaternion columns rounded in one pass
        poses = np.rint(poses / _RESOLUTION) * _RESOLUTION
        q = poses[:, 3:]
        poses[:, 3:] = q / np.sqrt(np.add.reduce(q * q, axis=1, keepdims=True))
        return poses

    def _hidden(self) -> np.ndarray:
        n = self.task_state.reached
        flags = [float(k < n) for k in range(len(EVENTS))]
        return np.array([*flags, float(self.upper_side() == "a"),
                         self.feeder_remaining() / len(PARTS)])

    @property
    def instruction(self) -> str:
        return ("flip the chassis, mount a gear and two wheels, flip it, mount a gear and two "
                "wheels, add the head, drive it with the remote")

    def takeover_snapshot(self) -> dict[str, Any]:
        return {"upper_side": self.upper_side(), "head": self.body_pos("head")}

    def wrong_branch(self, stage: str, start: dict[str, Any]) -> str | None:
        """After the last wheel of a side the scene looks the same either
        way; the expert flips after A2 (``flip_2``) and fetches the head
        after B2 (``head``). A takeover at ``flip_2`` went the wrong way if
        the head was moved more than :data:`MOVED` or mounted while side A
        stayed up; one at ``head`` if the chassis was turned over instead."""
        if not start:
            return None
        moved = float(np.linalg.norm(self.body_pos("head") - start["head"]))
        if stage == "flip_2" and self.upper_side() == start["upper_side"] and (
                moved > MOVED or self.head_installed()):
            return f"went for the head ({moved * 100:.1f} cm) instead of flipping"
        if stage == "head" and self.upper_side() != start["upper_side"]:
            return "turned the chassis over instead of fetching the head"
        return None

    def undo_from(self, event: str) -> None:
        """A perturbation undid ``event``: the stage goes back to it (every
        later event is to be reached again, in order) and the score loses
        its 0.1 (the other events keep theirs)."""
        self.task_state.reached = min(self.task_state.reached, EVENT_INDEX[event])
        self.task_state.credited.discard(event)

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> np.ndarray:
        """The scripted expert: a function of the state (the physics, the
        events reached, the feeder and the last action applied, which carries
        the arms' velocities), so it takes over from anywhere. The right hand
        flips the chassis, mounts the head and picks up the remote; the left
        mounts the gears and wheels and pushes the joystick."""
        n = self.task_state.reached
        if n >= len(EVENTS):
            return np.zeros(16, dtype=np.float32)
        return self._arms_action(self._left_plan(n), self._right_plan(n))

    def _turned(self, side: str, quat: np.ndarray) -> bool:
        return quat_angle(self.mocap_quat(side), quat) < ANGLE_READY

    def _park(self, side: str) -> ArmPlan:
        grip = 1.0 if self.holding(side) is not None else PICK_GRIP
        return ArmPlan(np.array([*PARK[side], CRUISE_Z]), grip=grip)

    def _pick(self, side: str, body: str) -> ArmPlan:
        """Open, come down around the part, close."""
        goal = self.body_pos(body) + np.array([0.0, 0.0, GRASP_ABOVE_CENTRE + GRASP_DEPTH])
        near = float(np.linalg.norm(goal - self.mocap_pos(side))) < 0.003
        return ArmPlan(goal, grip=1.0 if near and self._turned(side, NOMINAL_QUAT) else PICK_GRIP)

    def _place(self, side: str, site: str, target_site: str) -> ArmPlan:
        """Carry the held part so its ``site`` goes 1 mm above ``target_site``,
        its axis along the target's (the hand turns a part held askew); let go there."""
        target = self.site_pos(target_site)
        delta = target + np.array([0.0, 0.0, 0.001]) - self.site_pos(site)
        quat = self._aligning_quat(side, site, target_site)
        aligned = quat_angle(quat, self.mocap_quat(side)) < ANGLE_READY
        if float(np.linalg.norm(delta)) < 0.002 and aligned:
            return ArmPlan(self.mocap_pos(side), grip=PICK_GRIP, quat=quat)
        return ArmPlan(self.mocap_pos(side) + delta, grip=1.0, quat=quat)

    def _aligning_quat(self, side: str, site: str, target_site: str) -> np.ndarray:
        """The hand's orientation that turns the held part's ``site`` onto
        ``target_site``'s orientation, modulo the part's symmetry about its
        axis (the smallest rotation), as its snap-fit checks it."""
        body = self.model.body(int(self.model.site(site).bodyid[0])).name
        symmetry = SYMMETRY[part_type(body) if body != "head" else "head"]
        q_site, q_target = np.empty(4), np.empty(4)
        mujoco.mju_mat2Quat(q_site, self.data.site(site).xmat)
        mujoco.mju_mat2Quat(q_target, self.data.site(target_site).xmat)
        best, best_angle = q_target, math.pi
        for k in range(symmetry):
            turned = quat_mul(q_target, axis_quat((0, 0, 1), 2 * math.pi * k / symmetry))
            angle = quat_angle(turned, q_site)
            if angle < best_angle:
                best, best_angle = turned, angle
        if best_angle < ALIGN_DEADBAND and self._turned(side, NOMINAL_QUAT):
            return NOMINAL_QUAT  # near enough: the hand keeps its usual orientation
        turn = quat_mul(best, np.array([q_site[0], -q_site[1], -q_site[2], -q_site[3]]))
        return quat_mul(turn, self.mocap_quat(side))

    def _lower_face(self, part: str) -> str:
        """The insertion site of the part's face that points down."""
        up = float(self.data.xmat[self._body[part], 8])
        return f"{part}_{'bottom' if up >= 0 else 'top'}"

    def _let_go(self, side: str) -> ArmPlan:
        return ArmPlan(self.mocap_pos(side), grip=PICK_GRIP, route=False)

    def _left_plan(self, n: int) -> ArmPlan:
        held = self.holding("left")
        event = EVENTS[n]
        if event == "remote":
            if held is not None:
                return self._let_go("left")
            if not self._remote_up():  # wait above the knob while the right hand lifts it
                return ArmPlan(self._push_approach() + np.array([0.0, 0.0, 0.06]), grip=1.0)
            return self._push_joystick()
        if held is not None and held not in PARTS:
            return self._let_go("left")
        side = self.side_up()
        if event.startswith(("gear", "wheel")):
            kind = "gear" if side is None or self.free_socket(side, "gear") else "wheel"
            if held is not None:
                socket = self.free_socket(side, part_type(held)) if side else None
                if socket is None or not self._chassis_free_for_left():
                    return ArmPlan(np.array([*self.task_state.layout["spot"], CRUISE_Z]),
                                   grip=1.0)
                return self._place("left", self._lower_face(held), f"socket_{socket}")
            loose = self.loose_parts(kind)
            if loose:
                return self._pick("left", self._nearest("left", loose))
        if held is not None:
            return self._park("left")
        return self._park("left")

    def _nearest(self, side: str, bodies: list[str]) -> str:
        p = self.mocap_pos(side)
        return min(bodies, key=lambda b: float(np.sum((self.body_pos(b)[:2] - p[:2]) ** 2)))

    def _chassis_free_for_left(self) -> bool:
        """The chassis lies still and the right hand is well away from it."""
        right = self.mocap_pos("right")
        clear = right[0] > self.body_pos("chassis")[0] + CHASSIS_HALF[0] + 0.12 or (
            right[2] > CRUISE_Z - 0.01)
        return self.chassis_at_rest() and clear and self.holding("right") is None

    def _push_approach(self) -> np.ndarray:
        """Where the left palm lines up behind the knob, at its height."""
        return self._knob_rest() + np.array([0.0, -PUSH_BACK, -0.008 + PALM_HALF[2] + 0.05])

    def _push_joystick(self) -> ArmPlan:
        """Fingers closed, line up behind the knob at its height, push it +y and hold."""
        approach = self._push_approach()
        push = approach + np.array([0.0, PUSH_TRAVEL, 0.0])
        p = self.mocap_pos("left")
        on_line = (abs(p[0] - approach[0]) < 0.004 and abs(p[2] - approach[2]) < 0.004
                   and p[1] > approach[1] - 0.004)
        if on_line:
            if self.joystick_angle_deg() >= PUSH_ANGLE_DEG:
                return ArmPlan(p, grip=1.0, route=False)  # far enough: hold it there
            step = min(PUSH_SPEED / self.control_hz, max(0.0, float(push[1] - p[1])))
            return ArmPlan(p + np.array([0.0, step, 0.0]), grip=1.0, route=False)
        return ArmPlan(approach, grip=1.0)

    def _knob_rest(self) -> np.ndarray:
        """The knob's centre with the stick upright (the remote level)."""
        return self.body_pos("remote") + np.array([STICK_X, 0.0, REMOTE_HALF[2] + STICK_LENGTH])

    def _remote_lift_z(self) -> float:
        """The right palm's height with the remote lifted :data:`REMOTE_LIFT`."""
        return TABLE_Z + REMOTE_HALF[2] + REMOTE_LIFT + GRASP_ABOVE_CENTRE + GRASP_DEPTH

    def _remote_up(self) -> bool:
        """The right hand holds the remote within 2 mm of its lifted height
        (a pose the cameras see, never a velocity or a wait: the left sets
        off on what is observed, so that no moment of waiting aliases)."""
        return (self.holding("right") == "remote"
                and abs(self.mocap_pos("right")[2] - self._remote_lift_z()) < 0.002)

    def _lift_remote(self) -> ArmPlan:
        """Open wide, come down on the remote's -x half, close, lift it and hold it still."""
        if self.holding("right") != "remote":
            goal = self.body_pos("remote") + np.array(
                [REMOTE_GRASP_X, 0.0, GRASP_ABOVE_CENTRE + GRASP_DEPTH])
            near = float(np.linalg.norm(goal - self.mocap_pos("right"))) < 0.003
            closing = near and self._turned("right", NOMINAL_QUAT)
            return ArmPlan(goal, grip=1.0 if closing else REMOTE_GRIP)
        p = self.mocap_pos("right")
        return ArmPlan(np.array([p[0], p[1], self._remote_lift_z()]), grip=1.0, route=False)

    def _right_plan(self, n: int) -> ArmPlan:
        held = self.holding("right")
        event = EVENTS[n]
        if event in ("flip_1", "flip_2"):
            return self._flip("a" if event == "flip_1" else "b")
        if held == "chassis_handle":
            return self._let_go("right")
        if event == "remote":
            return self._let_go("right") if held not in (None, "remote") else self._lift_remote()
        if event == "head":
            if held == "head":
                gear = self.part_on(f"{self.upper_side()}_gear")
                if gear is None or self.side_up() is None:
                    return ArmPlan(np.array([*self.task_state.layout["head"], CRUISE_Z]),
                                   grip=1.0)
                return self._place("right", self._lower_face("head"), self.gear_seat(gear))
            if held is not None:
                return self._let_go("right")
            if not self.head_installed() and self._not_turned_from_flip():
                return self._pick("right", "head")
        if held is not None:
            return self._let_go("right")
        return self._retreat_right()

    def _not_turned_from_flip(self) -> bool:
        return self._turned("right", NOMINAL_QUAT) or self.mocap_pos("right")[2] > CRUISE_Z - 0.01

    def _turned_from_flip(self) -> bool:
        """The right hand is still rolled from a flip (nearer ``FLIPPED_QUAT``
        than ``HANDLE_QUAT``, and not upright)."""
        q = self.mocap_quat("right")
        return (quat_angle(q, FLIPPED_QUAT) < quat_angle(q, HANDLE_QUAT)
                and not self._turned("right", NOMINAL_QUAT))

    def _handle_grasp_palm(self) -> np.ndarray:
        """The palm's goal with the grasp site on the handle (fingers pointing -x)."""
        handle = self.body_pos("chassis_handle")
        return handle + np.array([0.01 + GRASP_DEPTH, 0.0, 0.0])

    def _flip(self, target: str) -> ArmPlan:
        """Take the handle from the side, lift, roll half a turn, set down, let go."""
        held = self.holding("right")
        if held is not None and held != "chassis_handle":
            return self._let_go("right")
        if held is None:
            if self.side_up() == target:
                return self._retreat_right()
            if self._turned_from_flip():
                return self._retreat_right()
            grasp = self._handle_grasp_palm()
            pre = grasp + np.array([HANDLE_PRE, 0.0, 0.0])
            p = self.mocap_pos("right")
            on_line = (abs(p[1] - grasp[1]) < 0.004 and abs(p[2] - grasp[2]) < 0.004
                       and p[0] < pre[0] + 0.004 and self._turned("right", HANDLE_QUAT))
            if on_line:
                at = float(np.linalg.norm(p - grasp)) < 0.003
                return ArmPlan(grasp, grip=1.0 if at else -1.0, quat=HANDLE_QUAT, route=False)
            return ArmPlan(pre, grip=-1.0, quat=HANDLE_QUAT)
        p = self.mocap_pos("right")
        turned = quat_angle(self.mocap_quat("right"), FLIPPED_QUAT)
        lift_z = REST_Z + LIFT
        if turned > ANGLE_READY:
            chassis_z = float(self.body_pos("chassis")[2])
            if self._turned("right", HANDLE_QUAT) and chassis_z < lift_z - 0.002:
                goal = p + np.array([0.0, 0.0, lift_z - chassis_z])
                return ArmPlan(goal, grip=1.0, quat=HANDLE_QUAT, route=False)
            if turned > math.radians(30):
                return ArmPlan(p, grip=1.0, turn=np.array([FLIP_RATE, 0.0, 0.0]), route=False)
            return ArmPlan(p, grip=1.0, quat=FLIPPED_QUAT, route=False)
        goal = self._set_down_goal()
        if float(np.linalg.norm(goal - p)) < 0.0003 and self._chassis_set_down():
            return ArmPlan(p, grip=-1.0, quat=FLIPPED_QUAT, route=False)
        return ArmPlan(goal, grip=1.0, quat=FLIPPED_QUAT, route=False)

    def _set_down_goal(self) -> np.ndarray:
        """The right hand's goal that puts the held chassis level on its start
        spot, pressed 0.3 mm onto the table: from the grasp's relative pose,
        not from where the chassis hangs (it sags more with more parts on)."""
        layout = self.task_state.layout["chassis"]
        target = np.array([layout[0], layout[1], REST_Z - 0.0003])
        rel_pos, rel_quat = self.welds.relpose(grasp_weld("right", "chassis_handle"))
        handle_offset, chassis_offset = np.empty(3), np.empty(3)
        mujoco.mju_rotVecQuat(handle_offset, rel_pos, FLIPPED_QUAT)
        mujoco.mju_rotVecQuat(chassis_offset,
                              np.array([-(CHASSIS_HALF[0] + HANDLE_HALF[0]), 0.0, 0.0]),
                              quat_mul(FLIPPED_QUAT, rel_quat))
        return target - handle_offset - chassis_offset

    def _chassis_set_down(self) -> bool:
        """The held chassis lies level on its spot (0.5 mm, 0.5 degrees)."""
        layout = self.task_state.layout["chassis"]
        c = self.body_pos("chassis")
        return (float(np.linalg.norm(c[:2] - layout)) < 0.0005 and abs(c[2] - REST_Z) < 0.0005
                and abs(self.chassis_up_z()) > math.cos(math.radians(0.5)))

    def _retreat_right(self) -> ArmPlan:
        """Off the handle (+x), up, turned back upright, then parked."""
        p = self.mocap_pos("right")
        q = self.mocap_quat("right")
        if self._turned("right", NOMINAL_QUAT):
            return self._park("right")
        handle = self.body_pos("chassis_handle")
        grip = -1.0
        if p[0] < handle[0] + HANDLE_HALF[0] + GRASP_DEPTH + 0.03 and abs(
                p[2] - handle[2]) < 0.06 and abs(p[1] - handle[1]) < 0.06:
            # Out along the handle's axis, not from where the hand let go: that
            # point sags with the chassis's load (heavier after flip 2), and the
            # retreat should not tell which flip it follows.
            goal = handle + np.array([HANDLE_HALF[0] + GRASP_DEPTH + 0.035, 0.0, 0.0])
            return ArmPlan(goal, grip=grip, quat=q, route=False)
        if p[2] < CRUISE_Z - 0.003:
            return ArmPlan(np.array([p[0], p[1], CRUISE_Z]), grip=grip, quat=q, route=False)
        if quat_angle(q, HANDLE_QUAT) > math.radians(30) and quat_angle(
                q, NOMINAL_QUAT) > math.radians(100):
            return ArmPlan(p, grip=grip, turn=np.array([-FLIP_RATE, 0.0, 0.0]), route=False)
        return ArmPlan(p, grip=grip, route=False)


STORAGE_Z = 0.03
"""Height of the waiting parts' centres above the housing's floor level (the table)."""


def _storage_relpos(k: int) -> tuple[float, float, float]:
    """Where part ``k`` of ``PART_ORDER`` waits, in the feeder's frame."""
    x, y = STORAGE_SLOTS[k]
    return (x, y, STORAGE_Z)


def _storage_pos(k: int) -> tuple[float, float, float]:
    x, y, z = _storage_relpos(k)
    return (FEEDER_XY[0] + x, FEEDER_XY[1] + y, TABLE_Z + z)


# -------------------------------------------------------------- MJCF parts
def _add_chassis(root: mjcf.RootElement) -> None:
    """The chassis: a core, a rim round each face, the sockets (sites, z out
    of the face) with their shafts and axles, and the handle (a child body)."""
    hx, hy, hz = CHASSIS_HALF
    body = root.worldbody.add("body", name="chassis", pos=(*CHASSIS_XY, REST_Z))
    free = body.add("freejoint", name="chassis_free")
    # The motor: force = ctrl * DRIVE_GAIN * (-DRIVE_SPEED - v_x), ctrl 0 (off) or 1.
    root.actuator.add("general", name="drive", joint=free, gear=(1, 0, 0, 0, 0, 0),
                      gaintype="affine", gainprm=(-DRIVE_GAIN * DRIVE_SPEED, 0, -DRIVE_GAIN),
                      biastype="none", ctrlrange=(0, 1), ctrllimited=True,
                      forcerange=(-DRIVE_FORCE, DRIVE_FORCE), forcelimited=True)
    body.add("geom", name="chassis_core", type="box", size=(hx, hy, FACE_Z),
             rgba=(0.95, 0.75, 0.15, 1), mass=0.3)
    rim_h = (hz - FACE_Z) / 2
    for sign in (1.0, -1.0):
        z = sign * (FACE_Z + rim_h)
        for sy in (1.0, -1.0):
            body.add("geom", type="box", size=(hx, RIM_WALL / 2, rim_h),
                     pos=(0, sy * (hy - RIM_WALL / 2), z), rgba=(0.85, 0.6, 0.1, 1),
                     mass=0.01, priority=1, friction=(0.2, 0.01, 0.001))
        for sx in (1.0, -1.0):
            body.add("geom", type="box", size=(RIM_WALL / 2, hy - RIM_WALL, rim_h),
                     pos=(sx * (hx - RIM_WALL / 2), 0, z), rgba=(0.85, 0.6, 0.1, 1),
                     mass=0.01, priority=1, friction=(0.2, 0.01, 0.001))
    for side, sign in (("a", 1.0), ("b", -1.0)):
        quat = (1, 0, 0, 0) if sign > 0 else (0, 1, 0, 0)
        for slot, x in SOCKET_X.items():
            body.add("site", name=f"socket_{side}_{slot}", pos=(x, 0, sign * FACE_Z), quat=quat,
                     size=(0.003,))
            body.add("geom", type="cylinder", size=(0.004, 0.008),
                     pos=(x, 0, sign * (FACE_Z + 0.008)), rgba=(0.7, 0.7, 0.75, 1),
                     contype=0, conaffinity=0, mass=0.001)
    handle = body.add("body", name="chassis_handle", pos=(hx + HANDLE_HALF[0], 0, 0))
    handle.add("geom", name="chassis_handle", type="box", size=HANDLE_HALF,
               rgba=(0.6, 0.45, 0.1, 1), mass=0.02)


def _add_feeder(root: mjcf.RootElement) -> None:
    """A closed housing (walls, roof, floor) and the presentation plate in front."""
    hx, hy, hz = FEEDER_HALF
    body = root.worldbody.add("body", name="feeder", pos=(*FEEDER_XY, TABLE_Z))
    wall, rgba = 0.005, (0.35, 0.4, 0.45, 1)
    for name, size, pos in (
        ("floor", (hx, hy, wall), (0, 0, wall)),
        ("roof", (hx, hy, wall), (0, 0, 2 * hz - wall)),
        ("front", (hx, wall, hz), (0, -hy + wall, hz)),
        ("back", (hx, wall, hz), (0, hy - wall, hz)),
        ("left", (wall, hy, hz), (-hx + wall, 0, hz)),
        ("right", (wall, hy, hz), (hx - wall, 0, hz)),
    ):
        body.add("geom", name=f"feeder_{name}", type="box", size=size, pos=pos, rgba=rgba)
    spot = root.worldbody.add("body", name="feeder_spot", pos=(*SPOT_XY, TABLE_Z))
    spot.add("geom", name="feeder_spot", type="box", size=SPOT_HALF, pos=(0, 0, SPOT_HALF[2]),
             rgba=(0.3, 0.3, 0.35, 1))


def _add_part(root: mjcf.RootElement, name: str, k: int) -> None:
    """A gear (yellow, with teeth) or a wheel (black, grey hub), upright; its
    insertion site at the bottom face, a gear's head seat on its top."""
    body = root.worldbody.add("body", name=name, pos=_storage_pos(PART_ORDER.index(name)))
    body.add("freejoint", name=f"{name}_free")
    h = PART_HALF_HEIGHT
    if part_type(name) == "gear":
        body.add("geom", name=name, type="cylinder", size=(GEAR_RADIUS - 0.003, h),
                 rgba=(0.2, 0.6, 0.3, 1), mass=0.03)
        for t in range(GEAR_TEETH):
            a = 2 * math.pi * t / GEAR_TEETH
            body.add("geom", type="box", size=(0.0025, 0.002, h * 0.9),
                     pos=((GEAR_RADIUS - 0.002) * math.cos(a), (GEAR_RADIUS - 0.002) * math.sin(a),
                          0),
                     euler=(0, 0, math.degrees(a)), rgba=(0.2, 0.6, 0.3, 1),
                     contype=0, conaffinity=0, mass=0.0001)
        # Where the head goes: on the top face (z up), or on the bottom face
        # (z out of it) for a gear mounted upside down.
        body.add("site", name=f"{name}_seat_top", pos=(0, 0, h), size=(0.003,))
        body.add("site", name=f"{name}_seat_bottom", pos=(0, 0, -h), quat=(0, 1, 0, 0),
                 size=(0.003,))
    else:
        body.add("geom", name=name, type="cylinder", size=(WHEEL_RADIUS, h),
                 rgba=(0.1, 0.1, 0.1, 1), mass=0.03)
        body.add("geom", type="cylinder", size=(0.008, h + 0.0005), rgba=(0.6, 0.6, 0.6, 1),
                 contype=0, conaffinity=0, mass=0.0001)
    _add_face_sites(body, name, h)


def _add_face_sites(body: mjcf.Element, name: str, half_height: float) -> None:
    """A part's two insertion sites, one on each flat face, z out of the
    part's other side: ``<name>_bottom`` on its bottom face (z up) and
    ``<name>_top`` on its top face (for the part mounted upside down)."""
    body.add("site", name=f"{name}_bottom", pos=(0, 0, -half_height), size=(0.003,))
    body.add("site", name=f"{name}_top", pos=(0, 0, half_height), quat=(0, 1, 0, 0),
             size=(0.003,))


def _add_head(root: mjcf.RootElement) -> None:
    body = root.worldbody.add("body", name="head", pos=(*HEAD_XY, TABLE_Z + HEAD_HALF))
    body.add("freejoint", name="head_free")
    body.add("geom", name="head", type="box", size=(HEAD_HALF,) * 3, rgba=(0.85, 0.1, 0.1, 1),
             mass=0.04)
    for sx in (-1.0, 1.0):
        body.add("geom", type="sphere", size=(0.004,),
                 pos=(sx * 0.008, -HEAD_HALF, 0.006), rgba=(1, 1, 1, 1),
                 contype=0, conaffinity=0, mass=0.0001)
    _add_face_sites(body, "head", HEAD_HALF)


def _add_remote(root: mjcf.RootElement) -> None:
    """The remote (a box) and its joystick: a stick on a spring hinge about x."""
    body = root.worldbody.add("body", name="remote", pos=(*REMOTE_XY, TABLE_Z + REMOTE_HALF[2]))
    body.add("freejoint", name="remote_free")
    body.add("geom", name="remote", type="box", size=REMOTE_HALF, rgba=(0.2, 0.2, 0.25, 1),
             mass=0.3)
    stick = body.add("body", name="joystick", pos=(STICK_X, 0, REMOTE_HALF[2]))
    stick.add("joint", name="joystick_hinge", type="hinge", axis=(1, 0, 0),
              range=(-JOYSTICK_RANGE_DEG, JOYSTICK_RANGE_DEG), limited=True, stiffness=0.02,
              damping=0.002, armature=0.0001)
    stick.add("geom", name="joystick_stick", type="cylinder",
              size=(0.004, (STICK_LENGTH - KNOB_RADIUS) / 2),
              pos=(0, 0, (STICK_LENGTH - KNOB_RADIUS) / 2), rgba=(0.1, 0.1, 0.1, 1), mass=0.002)
    stick.add("geom", name="joystick_knob", type="sphere", size=(KNOB_RADIUS,),
              pos=(0, 0, STICK_LENGTH), rgba=(0.85, 0.1, 0.1, 1), mass=0.002)


# ------------------------------------------------------------ perturbations
def remove_wheel(env: GearBotEnv) -> bool:
    """Take the last wheel mounted on the upper face off and return it into the feeder."""
    side = env.side_up()
    if side is None:
        return False
    for slot in ("wheel_2", "wheel_1"):
        socket = f"{side}_{slot}"
        part = env.part_on(socket)
        if part is None:
            continue
        count = env.wheels_on(side)
        env.welds.deactivate(f"{part}_on_{socket}")
        del env.task_state.installed[socket]
        set_free_pose(env.model, env.data, part, _storage_pos(PART_ORDER.index(part)))
        env.welds.activate_at(f"{part}_stored", _storage_relpos(PART_ORDER.index(part)),
                              (1, 0, 0, 0))
        env.task_state.queue.insert(0, part)
        mujoco.mj_forward(env.model, env.data)
        env.undo_from(f"wheel_{side}{count}")
        return True
    return False


GearBotEnv.hooks = {
    "remove_wheel": Hook(
        "remove_wheel", remove_wheel,
        PerturbationSchedule("remove_wheel", after_stage="wheel_a2", delay_s=1.0),
        "takes the last wheel mounted on the upper face off and returns it into the feeder",
    ),
}

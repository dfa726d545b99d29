"""Circuit-v0: snap two or three circuit components into a board, in order.

Read top to bottom: constants, the MJCF build, the named physics accessors,
the task logic and rubric, the one-shot demonstration (the scripted hand),
the scripted expert, the perturbation hook. The 80-configuration table, the
split and the instruction text live in :mod:`ltbench.envs.circuit_configs`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import mujoco
import numpy as np
from dm_control import mjcf

from ltbench.core.errors import ConfigError
from ltbench.core.types import ARM_NAMES, TaskSpec
from ltbench.envs.base import MAX_ANG_SPEED, MAX_SPEED, LtbenchEnv, grasp_weld
from ltbench.envs.circuit_configs import (
    CONDUCTORS,
    LOADS,
    N_CONFIGS,
    ONE_SHOT_INSTRUCTION,
    SLOTS,
    CircuitConfig,
    all_configs,
    split_ids,
    split_of,
)
from ltbench.envs.circuit_configs import config as config_by_id
from ltbench.envs.mechanics import SnapFit, add_weld, reduce_symmetry_rows
from ltbench.envs.parts import add_socket, set_free_pose
from ltbench.envs.perturbation import Hook, PerturbationSchedule
from ltbench.envs.rubric import RubricResult
from ltbench.envs.scene import (
    PALM_HALF,
    TABLE_Z,
    TIP_BELOW_PALM,
    GripperModel,
    add_grippers,
    build_arena,
    compile_model,
    quat_mul,
)
from ltbench.envs.specs import CIRCUIT
from ltbench.envs.views import numbers

# ------------------------------------------------------------------ constants
PARTS = ("red_led", "green_led", "colorful_led", "lamp", "motor", "wire_a", "wire_b",
         "switch", "button")
"""The inventory, one body each, on the table in every episode."""
KIND = {"red_led": "red_led", "green_led": "green_led", "colorful_led": "colorful_led",
        "lamp": "lamp", "motor": "motor", "wire_a": "wire", "wire_b": "wire",
        "switch": "switch", "button": "button"}
PARTS_OF_KIND = {kind: tuple(p for p in PARTS if KIND[p] == kind) for kind in set(KIND.values())}
LIGHTS = ("red_led", "green_led", "colorful_led", "lamp")
EXTRA_OBJECTS = ("switch_cap", "button_cap", "motor_rotor", "glow", "hand")
BASE_HALF = (0.016, 0.016, 0.02)
"""Half sizes of every component's square base (where it is grasped)."""
SYMMETRY = 4
"""The components are square and their tops round: 4-fold symmetric about z."""
CAP_HALF = 0.004
"""Half height of the switch's and the button's caps."""
CAP_TRAVEL = 0.006
PRESS_DEPTH = 0.004
"""A cap pushed at least this deep (divided by ``tolerance_scale``) is pressed."""
RELEASE_DEPTH = 0.003
"""A cap must come back above this depth before it can be pressed again."""
LATCH_DEPTH = 0.002
"""A switch that is on holds its cap this far down (visible)."""
ROTOR_SPEED = 2 * np.pi
"""The motor's rotor speed while powered, rad/s."""
BOARD_XY = (0.0, 0.2)
BOARD_HALF = (0.145, 0.05, 0.006)
SLOT_X = {"L": -0.09, "M": 0.0, "R": 0.09}
SOCKET_TOP = TABLE_Z + 2 * BOARD_HALF[2] + 0.01
"""Height of the socket sites (the plates' top faces on the board)."""
CELLS_X = (-0.40, -0.24, -0.08, 0.08, 0.24, 0.40)
CELLS_Y = (-0.22, -0.06)
CELL_JITTER = 0.02
YAW_RANGE = np.radians(40.0)
"""Layout: each part in its own cell of a 6 x 2 grid in front of the board,
jittered by up to 2 cm, turned by up to 40 degrees."""
SNAP_SEARCH = 0.012
"""Parts farther than this from a socket are not checked for a snap (speed)."""

# The robot's expert
EXPERT_SPEED = 0.12
"""The expert's speed in m/s (an action of 0.8)."""
LANDING = 0.0008
"""The expert lands exactly on a waypoint once within one step plus this."""
XY_TOLERANCE = 0.0015
YAW_TOLERANCE = np.radians(2.0)
GRASP_BELOW_PALM = PALM_HALF[2] + 0.03
"""Depth of the grasp site below the palm (ltbench.envs.scene)."""
GRASP_ABOVE_CENTRE = 0.002
MOCAP_TRAVEL_Z = TABLE_Z + 0.17
"""Palm height while travelling: fingertips 11 cm above the table."""
IDLE_Z = TABLE_Z + 0.30
HOME = {"left": (-0.42, -0.30, IDLE_Z), "right": (0.42, -0.30, IDLE_Z)}
"""Where the arms park: at the start, during a demonstration, and when idle."""
RELEASE_GAP = 0.002
"""The expert lets go with the part's site this far above the socket's site."""
PRESS_COMMAND = 0.005
"""The expert (and the hand) push a cap's top this far down."""
FINGERS_CLOSED = 0.003
"""The expert presses a cap only with fingers closed to this opening."""

# The demonstration's scripted hand
HAND_SPEED = 0.3
HAND_ANG_SPEED = 3.0
HAND_GRIP = (-0.04, 0.0, 0.01)
"""Where the hand's fingertip sits relative to a part's centre as it takes
and carries it: beside it, so the finger (which collides with caps, to
press them) never comes down on a carried switch's or button's cap."""
HAND_PRESS_SPEED = 0.03
HAND_SLOW_ABOVE = 0.02
"""The hand's finger moves at ``HAND_PRESS_SPEED`` in its last 2 cm onto a
cap: a kinematic body must not jump into what it presses."""
HAND_TRAVEL_Z = TABLE_Z + 0.16
HAND_REST = (0.0, -0.36, TABLE_Z + 0.25)
PARKED_BELOW = (0.0, 0.0, -0.5)
"""Out of sight under the floor: the hand in the robot phase, the glow when dark."""
_COLLIDE_CAPS = 4
"""Collision bit shared only by the caps and the hand's finger."""

_RGBA = {
    "red_led": (0.3, 0.3, 0.32, 1), "green_led": (0.3, 0.3, 0.32, 1),
    "colorful_led": (0.3, 0.3, 0.32, 1), "lamp": (0.85, 0.78, 0.6, 1),
    "motor": (0.62, 0.64, 0.68, 1), "wire": (0.15, 0.35, 0.8, 1),
    "switch": (0.1, 0.1, 0.1, 1), "button": (0.45, 0.45, 0.45, 1),
}
_LIGHT_RGBA = {  # (dark, lit)
    "red_led": ((0.4, 0.05, 0.05, 1), (1.0, 0.25, 0.2, 1)),
    "green_led": ((0.05, 0.35, 0.08, 1), (0.35, 1.0, 0.35, 1)),
    "colorful_led": ((0.3, 0.15, 0.4, 1), (1.0, 0.6, 1.0, 1)),
    "lamp": ((0.5, 0.5, 0.42, 1), (1.0, 0.95, 0.45, 1)),
}
_BULB = {"red_led": 0.009, "green_led": 0.009, "colorful_led": 0.009, "lamp": 0.011}


class _Attachments(NamedTuple):
    slot_contents: dict[str, str | None]
    """Slot -> the part snapped into it."""
    installed: dict[str, str | None]
    """Part -> the slot it is snapped into."""
    hand: str | None
    """The part the demonstration's hand carries."""


@dataclass
class DemoState:
    """The demonstration's bookkeeping (one-shot mode)."""

    active: bool = False
    carried: str | None = None
    """The part the hand carries."""
    on: bool = False
    """The hand has powered the circuit on."""
    done: bool = False
    """The hand is back at its rest pose after the assembly: the scene resets."""


@dataclass
class CircuitState:
    """Everything Circuit keeps per episode, besides the simulator."""

    config: int = 0
    layout: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    """The robot phase's layout: part -> (x, y, yaw)."""
    demo_layout: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    demo: DemoState = field(default_factory=DemoState)
    switch_on: bool = False
    cap_down: dict[str, bool] = field(default_factory=lambda: {"switch": False, "button": False})
    turned_on: bool = False
    """Latched once the robot powers a complete target circuit that has a control."""
    installs: list[tuple[str, str]] = field(default_factory=list)
    """(part, slot) in the order the robot installed them (still installed or not)."""
    broken: str | None = None


class CircuitEnv(LtbenchEnv):
    """Snap a load and one or two conductors into a board, in a given order.

    ## Description
    A circuit board with three sockets, L, M and R (left to right, 9 cm
    apart), stands at the back of the table. The full inventory lies in front
    of it in every episode: red LED, green LED, colorful LED, lamp, motor
    (the *loads*), two snap wires, a switch and a press button (the
    *conductors*; switch and button are the *controls*). Each is a real
    body: a 3.2 cm square base (grasped by its sides) with its feature on
    top (a bulb, a rotor, a stripe, a cap). A part snaps into a free socket
    when a gripper lets go of it within 5 mm and 10 degrees (modulo a
    quarter turn) of the socket (``ltbench.envs.mechanics.SnapFit``); an installed
    part cannot be grasped again. The target (one of the 80 configurations
    of ``ltbench.envs.circuit_configs``) puts a load in L and conductors in R (and M
    for three pieces), assembled left-first (L, M, R) or right-first (R, M,
    L). The circuit is *powered* when L holds a load, R a conductor, M a
    conductor or nothing, every switch in it is on and every press button
    in it is held down. Switch and button are pressed from above, on their
    caps (pushed 4 mm or more): the switch toggles and stays (its cap rests
    2 mm down while on), the button conducts only while held. A powered LED
    or lamp lights (its bulb brightens and glows), a powered motor turns its
    rotor.

    ## Action Space
    The framework's 16-dimensional action (``ltbench.envs.base``). In the
    demonstration phase of ``one_shot`` mode actions are checked (shape,
    finite) and then ignored: the arms stay parked.

    ## Observation Space
    The framework's observation. ``objects`` rows, in order: the nine parts
    ``red_led``, ``green_led``, ``colorful_led``, ``lamp``, ``motor``,
    ``wire_a``, ``wire_b``, ``switch``, ``button`` (base centre; orientation
    reduced modulo a quarter turn about the part's axis, as the parts are
    4-fold symmetric), then ``switch_cap`` and ``button_cap`` (a pressed or
    latched cap sits lower), ``motor_rotor`` (its orientation turns while
    powered), ``glow`` (the light of a powered LED or lamp, 2 mm above its
    bulb: seen only while lit, zeros and ``visible = 0`` when dark) and
    ``hand`` (the demonstration's scripted hand; out of sight, zeros, in the
    robot phase and in ``language`` mode). ``instruction``: the target in
    words in ``language`` mode (``"assemble red LED in left, switch in
    right, left first"``, see ``ltbench.envs.circuit_configs``), always
    ``"assemble circuit"`` in ``one_shot`` mode. ``phase``: 1 during the
    demonstration, else 0. ``hidden`` (privileged): the target
    configuration, 13 flags: the load in L (5, one-hot), M (empty, wire,
    switch, button: 4, one-hot), R (wire, switch, button: 3, one-hot) and
    right-first.

    ## Rubric
    As the paper's appendix (DESIGN 3.3), with ``k`` the number of
    milestones: 2-piece without control, +1/2 per component; 2-piece with a
    control, +1/3 per component and +1/3 when on; 3-piece without, +1/3 per
    component; 3-piece with, +1/4 per component and +1/4 when on. Parts:
    ``place_first``, ``place_second``, ``place_third`` (the target's slots
    in its assembly order; a slot counts while it holds a part of the target
    kind, both snap wires being alike) and ``turn_on`` (latched the first
    time the completed target circuit is powered). **Order rule**: every
    install must go to the first slot, in the target's order, that does not
    yet hold its part, and be of the kind the target puts there; any other
    install (a slot out of order, a slot the target leaves empty, a wrong
    component) breaks the rule: the score is 0 and the episode ends
    (``info["broken"]`` says what happened). The paper gives "no partial
    credit if the assembly order is wrong"; ltbench applies the same rule to
    a wrong slot and a wrong component, which it reads as stricter cases of
    the same fault: the paper's credit is per target component installed,
    and a part in a slot the target leaves empty, or of another kind than
    the target's, is none of them and makes the board a different circuit
    from there on, as a wrong order does. A configuration without a
    control succeeds when its last piece is in; one with, when it is then
    powered (the switch turned on, the button pressed). Stage names:
    ``demonstration`` (one-shot only), then the configuration's milestones,
    then ``done``; stages the configuration lacks are skipped.

    ## Aliasing
    ``language`` mode has no aliased decision points: the instruction names
    the target and every install changes the scene. ``one_shot`` mode is
    aliased by design: the robot phase starts from a layout drawn from the
    seed alone, the same for every configuration, and the instruction is
    always ``"assemble circuit"``, so the first robot-phase observation is
    identical for all 80 targets while the expert goes for different parts;
    the target lives only in the demonstration, tens of seconds back. With
    ``hidden`` (the target) the audit finds no aliased points. The stage
    probe has no aliased stage pair to test (``aliased_stage_pairs`` is
    empty): the aliasing is between configurations, not stages.

    ## Starting State
    From ``np_random``: the robot phase's layout, then (drawn in both modes,
    so a seed gives the same robot layout in both) the demonstration's
    layout, then, unless ``options["config"]`` or the constructor's
    ``config`` names one, the configuration (uniform over ``split``'s
    configurations, or over all 80). A layout puts each part in its own cell
    of a 6 x 2 grid (16 x 16 cm cells) in front of the board, jittered by up
    to 2 cm and turned by up to 40 degrees; the layout never depends on the
    target. Both arms start parked high at the front corners.

    ## One-shot mode
    The episode opens with the demonstration (``phase = 1``): a scripted
    hand, a separate visible body (skin-coloured palm and finger; not the
    robot), assembles the target in its order and presses its control, on
    the demonstration layout. The hand is a mocap body that moves
    kinematically, carries a part through a weld constraint (a stand-in for
    a person's grip, its fingertip beside the part) and presses caps with
    its finger (a real contact; the finger collides with the caps only); the
    parts snap in by the same snap-fit rule as the robot's. Once the hand
    is back at its start pose, the scene is reset, as a person resets it: the
    parts are put at the robot phase's layout at rest (all snaps released,
    switch off) and the hand leaves the scene; the robot phase (``phase =
    0``) begins in the same gymnasium episode. The rubric counts only the
    robot phase. The demonstration lasts 10 to 20 s.

    ## Episode End
    Success, or a broken rule (terminated). The time limit (90 s of simulated
    time, at every control rate) truncates; in ``one_shot``
    mode it includes the demonstration. The expert needs 20 to 35 s in
    ``language`` mode and 35 to 55 s in ``one_shot`` mode.

    ## Perturbations
    ``remove_component``: a person takes out the component the robot
    installed last and puts it back, at rest, where it lay at the start
    (its layout cell); it undoes that install (the score drops by its
    share; recovered when the score is back). Default schedule: 1 s after
    stage ``place_second`` begins (so the first component is taken out).

    ## Arguments
    Those of ``LtbenchEnv``; ``mode`` ``"language"`` (default) or
    ``"one_shot"``; ``config`` (an id 0..79) or ``split`` (``"train"`` or
    ``"test"``) choose the configurations, and reset options
    ``{"config": id}`` or ``{"split": name}`` override them for one episode.

    ## Version History
    - v0: first version.
    """

    task: ClassVar[TaskSpec] = CIRCUIT
    task_id: ClassVar[str] = CIRCUIT.id
    object_names: ClassVar[tuple[str, ...]] = PARTS + EXTRA_OBJECTS
    stage_names: ClassVar[tuple[str, ...]] = (
        "demonstration", "place_first", "place_second", "place_third", "turn_on", "done"
    )
    hidden_names: ClassVar[tuple[str, ...]] = (
        *(f"left_{k}" for k in LOADS), "middle_empty", *(f"middle_{k}" for k in CONDUCTORS),
        *(f"right_{k}" for k in CONDUCTORS), "right_first",
    )
    modes: ClassVar[tuple[str, ...]] = CIRCUIT.modes
    graspable: ClassVar[tuple[str, ...]] = PARTS
    aliased_stage_pairs: ClassVar[tuple[tuple[str, str], ...]] = ()
    leak_object: ClassVar[tuple[str, int]] = ("red_led", 2)
    task_state: CircuitState
    _rubric_cache: ClassVar[dict[tuple[Any, ...], RubricResult]] = {}

    def __init__(self, render_mode: str | None = None, *, config: int | None = None,
                 split: str | None = None, **kwargs: Any) -> None:
        self._default_config = None if config is None else config_by_id(config).id
        self._default_split = split
        if split is not None:
            split_ids(split)
        super().__init__(render_mode, **kwargs)
        m = self.model
        self._snap_eq = np.array([[m.equality(_snap_weld(p, s)).id for s in SLOTS]
                                  for p in PARTS])
        self._hand_eq = np.array([m.equality(_hand_weld(p)).id for p in PARTS])
        self._part_body = np.array([m.body(p).id for p in PARTS])
        self._part_site = np.array([m.site(f"{p}_site").id for p in PARTS])
        self._socket_site = np.array([m.site(f"socket_{s}_site").id for s in SLOTS])
        self._cap_qpos = {c: int(m.joint(f"{c}_cap_slide").qposadr[0]) for c in ("switch",
                                                                                  "button")}
        self._cap_act = {c: m.actuator(f"{c}_cap_spring").id for c in ("switch", "button")}
        self._rotor_act = m.actuator("motor_rotor_drive").id
        self._glow_mocap = int(m.body("glow").mocapid[0])
        self._hand_mocap = int(m.body("hand").mocapid[0])
        self._light_mat = {p: m.material(f"{p}_bulb").id for p in LIGHTS}
        self._mat_rgba, self._mat_emission = numbers(m.mat_rgba), numbers(m.mat_emission)
        """The bulbs' colours (the model's, float32), written a number at a time."""
        self._attachments_of: tuple[bytes | None, _Attachments] = (
            None, _Attachments({}, {}, None))
        """The welds' flags and :meth:`_attachments` for them."""
        self.task_state = CircuitState(config=self._default_config or 0)

    # ------------------------------------------------------------------ build
    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, GripperModel]]:
        root = build_arena("circuit", self.timestep)
        board = root.worldbody.add("body", name="board", pos=(*BOARD_XY, TABLE_Z))
        board.add("geom", name="board", type="box", size=BOARD_HALF, pos=(0, 0, BOARD_HALF[2]),
                  rgba=(0.1, 0.42, 0.2, 1))
        for slot in SLOTS:
            add_socket(root, f"socket_{slot}", (SLOT_X[slot], 0.0, 2 * BOARD_HALF[2]),
                       parent=board)
        for k, part in enumerate(PARTS):
            _add_component(root, part, KIND[part], (CELLS_X[k % 6], CELLS_Y[k // 6]))
        glow = root.worldbody.add("body", name="glow", mocap=True, pos=PARKED_BELOW)
        glow.add("site", name="glow", size=(0.002,), rgba=(1, 1, 1, 0))
        _add_hand(root)
        grippers = add_grippers(root, HOME)
        for part in PARTS:
            for side in ARM_NAMES:
                add_weld(root, grasp_weld(side, part), f"{side}/palm", part)
            for slot in SLOTS:
                add_weld(root, _snap_weld(part, slot), f"socket_{slot}", part)
            add_weld(root, _hand_weld(part), "hand", part)
        self.snaps = {(p, s): SnapFit(f"{p}_site", f"socket_{s}_site", _snap_weld(p, s),
                                      symmetry=SYMMETRY) for p in PARTS for s in SLOTS}
        return compile_model(root), grippers

    @classmethod
    def config_ids(cls, split: str | None = None) -> tuple[int, ...]:
        """The configuration ids of a split (``"train"``, ``"test"``), all 80 for ``None``."""
        return tuple(range(N_CONFIGS)) if split is None else split_ids(split)

    # ------------------------------------------------------------- accessors
    @property
    def config(self) -> int:
        """The episode's configuration id."""
        return self.task_state.config

    @property
    def target(self) -> CircuitConfig:
        return all_configs()[self.task_state.config]

    @property
    def split(self) -> str:
        return split_of(self.task_state.config)

    def slot_contents(self) -> dict[str, str | None]:
        """Slot -> the part snapped into it, or ``None``."""
        return dict(self._attachments().slot_contents)

    def installed_slot(self, part: str) -> str | None:
        return self._attachments().installed[part]

    def _attachments(self) -> _Attachments:
        """What is snapped where and what the hand carries: a function of the
        welds' flags alone, worked out again only when a flag changed (the
        rules ask for it several times a step)."""
        flags = self.views.eq_active.tobytes()
        if flags != self._attachments_of[0]:
            snapped = [[flags[eq] for eq in row] for row in self._snap_eq.tolist()]
            contents: dict[str, str | None] = dict.fromkeys(SLOTS)
            for part, row in zip(PARTS, snapped, strict=True):  # a later part wins, as before
                for slot, on in zip(SLOTS, row, strict=True):
                    if on:
                        contents[slot] = part
            installed = {part: next((slot for slot, on in zip(SLOTS, row, strict=True) if on),
                                    None) for part, row in zip(PARTS, snapped, strict=True)}
            hand = next((part for part, eq in zip(PARTS, self._hand_eq.tolist(), strict=True)
                         if flags[eq]), None)
            self._attachments_of = (flags, _Attachments(contents, installed, hand))
        return self._attachments_of[1]

    def cap_depth(self, control: str) -> float:
        """How far the switch's or the button's cap is pushed down, in metres."""
        return -self.views.qpos[self._cap_qpos[control]]

    def switch_on(self) -> bool:
        return self.task_state.switch_on

    def button_pressed(self) -> bool:
        return self.task_state.cap_down["button"]

    def powered(self) -> bool:
        """Whether the board's circuit conducts (see the class docstring)."""
        c = self.slot_contents()
        kinds = {s: None if p is None else KIND[p] for s, p in c.items()}
        if kinds["L"] not in LOADS or kinds["R"] not in CONDUCTORS:
            return False
        if kinds["M"] is not None and kinds["M"] not in CONDUCTORS:
            return False
        in_circuit = {kinds["M"], kinds["R"]}
        if "switch" in in_circuit and not self.switch_on():
            return False
        return not ("button" in in_circuit and not self.button_pressed())

    def lit_load(self) -> str | None:
        """The load that is powered (the part in L), or ``None``."""
        return self.slot_contents()["L"] if self.powered() else None

    def rotor_angle(self) -> float:
        return float(self.data.joint("motor_rotor_hinge").qpos[0])

    def hand_attached(self) -> str | None:
        """The part the demonstration's hand carries, or ``None``."""
        return self._attachments().hand

    def part_site(self, part: str) -> np.ndarray:
        return self.data.site_xpos[self._part_site[PARTS.index(part)]].copy()

    def socket_site(self, slot: str) -> np.ndarray:
        return self.data.site_xpos[self._socket_site[SLOTS.index(slot)]].copy()

    def part_pos(self, part: str) -> np.ndarray:
        return self.data.xpos[self._part_body[PARTS.index(part)]].copy()

    def part_yaw(self, part: str) -> float:
        return _yaw(self.data.xquat[self._part_body[PARTS.index(part)]])

    def cap_top(self, control: str) -> np.ndarray:
        """Where the top of a control's cap is when not pushed (world frame)."""
        body = self._part_body[PARTS.index(control)]
        up = self.data.xmat[body].reshape(3, 3)[:, 2]
        return self.data.xpos[body] + up * (BASE_HALF[2] + 2 * CAP_HALF)

    # ------------------------------------------------------------- task logic
    def _initialize_episode(self, options: dict[str, Any]) -> None:
        rng = self.np_random
        layout = _draw_layout(rng)
        demo_layout = _draw_layout(rng)
        cfg = self._choose_config(options, rng)
        state = CircuitState(config=cfg, layout=layout, demo_layout=demo_layout)
        state.demo.active = self.mode == "one_shot"
        self.task_state = state
        self._place_scene(demo_layout if state.demo.active else layout)
        self.data.mocap_pos[self._hand_mocap] = HAND_REST if state.demo.active else PARKED_BELOW
        self.data.mocap_quat[self._hand_mocap] = (1, 0, 0, 0)

    def _choose_config(self, options: dict[str, Any], rng: np.random.Generator) -> int:
        if options.get("config") is not None:
            return config_by_id(options["config"]).id
        split = options.get("split", self._default_split)
        if split is None and self._default_config is not None:
            return self._default_config
        ids = split_ids(split) if split is not None else tuple(range(N_CONFIGS))
        return int(ids[int(rng.integers(len(ids)))])

    def _place_scene(self, layout: dict[str, tuple[float, float, float]]) -> None:
        """Parts at a layout, at rest; arms parked; caps up; nothing snapped or lit."""
        for part, (x, y, yaw) in layout.items():
            set_free_pose(self.model, self.data, part, (x, y, TABLE_Z + BASE_HALF[2]),
                          _yaw_quat(yaw))
        for side in ARM_NAMES:
            self.place_gripper(side, HOME[side])
        for control, act in self._cap_act.items():
            self.data.qpos[self._cap_qpos[control]] = 0.0
            self.data.ctrl[act] = 0.0
        self.data.qpos[self.model.joint("motor_rotor_hinge").qposadr[0]] = 0.0
        self.data.qvel[:] = 0.0
        self._refresh_indicators()

    def _after_reset(self) -> None:
        self._refresh_indicators()

    def set_state(self, snapshot: dict[str, Any]) -> dict[str, Any]:
        super().set_state(snapshot)
        self._refresh_indicators()  # the lights live in the model (materials)
        return self._observation()

    def _apply_action(self, a: list[float]) -> None:
        if not self.task_state.demo.active:
            super()._apply_action(a)

    def _phase(self) -> int:
        return int(self.task_state.demo.active)

    def _grasp_allowed(self, side: str, part: str) -> bool:
        free = self.installed_slot(part) is None and self.hand_attached() != part
        return free and super()._grasp_allowed(side, part)

    def _after_control_step(self) -> None:
        state = self.task_state
        if state.demo.active:
            self._demo_step()
        self._update_caps()
        for part, slot in self._update_snaps():
            if not state.demo.active:
                self._check_install(part, slot)
        if not state.demo.active and self.target.control and not state.turned_on:
            state.turned_on = self._target_filled() and self.powered()
        if state.demo.active and state.demo.done:
            self._start_robot_phase()
        self._refresh_indicators()

    def _update_caps(self) -> None:
        state = self.task_state
        threshold = PRESS_DEPTH / self.tolerance_scale
        for control in ("switch", "button"):
            depth = self.cap_depth(control)
            if state.cap_down[control]:
                state.cap_down[control] = depth > RELEASE_DEPTH
            elif depth >= threshold:
                state.cap_down[control] = True
                if control == "switch":
                    state.switch_on = not state.switch_on
        self.views.ctrl[self._cap_act["switch"]] = -LATCH_DEPTH if state.switch_on else 0.0

    def _update_snaps(self) -> list[tuple[str, str]]:
        """Snap in every free part let go near a free socket; returns the new installs."""
        installed = self._attachments().installed
        filled = self._attachments().slot_contents
        site_xpos = self.views.site_xpos
        sockets = [(j, slot, site_xpos[s, 0], site_xpos[s, 1], site_xpos[s, 2])
                   for j, (slot, s) in enumerate(zip(SLOTS, self._socket_site.tolist(),
                                                     strict=True)) if filled[slot] is None]
        near = []  # (part, slot) pairs within SNAP_SEARCH, in the order of the parts
        for part, site in zip(PARTS, self._part_site.tolist(), strict=True):
            if installed[part] is not None:
                continue
            px, py, pz = site_xpos[site, 0], site_xpos[site, 1], site_xpos[site, 2]
            for _, slot, sx, sy, sz in sockets:
                dx, dy, dz = px - sx, py - sy, pz - sz
                if math.sqrt(dx * dx + dy * dy + dz * dz) < SNAP_SEARCH:
                    near.append((part, slot))
        hand = self.hand_attached()
        installs = []
        for part, slot in near:
            if part == hand or self.installed_slot(part) or self.slot_contents()[slot]:
                continue
            if self.snaps[(part, slot)].update(self):
                installs.append((part, slot))
        return installs

    def _check_install(self, part: str, slot: str) -> None:
        """The order rule, applied to a new install by the robot."""
        state = self.task_state
        state.installs.append((part, slot))
        if state.broken is not None:
            return
        target = self.target
        filled = self._filled(exclude=slot)
        expected = next((s for s in target.sequence if not filled[s]), None)
        want = target.slots.get(slot)
        if want is None:
            state.broken = f"wrong slot: {part} put in {slot}, which this circuit leaves empty"
        elif KIND[part] != want:
            state.broken = f"wrong component: {part} in {slot}, the target has {want} there"
        elif slot != expected:
            state.broken = f"wrong order: {slot} installed before {expected}"

    def _filled(self, exclude: str | None = None) -> dict[str, bool]:
        """Per target slot, whether it holds a part of the target's kind."""
        contents = self.slot_contents()
        return {s: s != exclude and contents[s] is not None and KIND[contents[s] or ""] == k
                for s, k in self.target.slots.items()}

    def _target_filled(self) -> bool:
        return all(self._filled().values())

    def _refresh_indicators(self) -> None:
        """Light the powered load, turn the powered motor, move the glow."""
        lit = self.lit_load()
        rgba, emission = self._mat_rgba, self._mat_emission
        for part, mat in self._light_mat.items():
            dark, bright = _LIGHT_RGBA[part]
            rgba[mat, 0], rgba[mat, 1], rgba[mat, 2], rgba[mat, 3] = (
                bright if part == lit else dark)
            emission[mat] = 0.9 if part == lit else 0.0
        views = self.views
        views.ctrl[self._rotor_act] = ROTOR_SPEED if lit == "motor" else 0.0
        if lit in LIGHTS:
            body = self._part_body[PARTS.index(lit)]
            xpos, xmat, lift = views.xpos, views.xmat, BASE_HALF[2] + _BULB[lit] + 0.002
            pos = (xpos[body, 0] + xmat[body, 2] * lift, xpos[body, 1] + xmat[body, 5] * lift,
                   xpos[body, 2] + xmat[body, 8] * lift)  # along the part's up axis
        else:
            pos = PARKED_BELOW
        glow, mocap_pos = self._glow_mocap, views.mocap_pos
        if (mocap_pos[glow, 0], mocap_pos[glow, 1], mocap_pos[glow, 2]) != pos:
            mocap_pos[glow, 0], mocap_pos[glow, 1], mocap_pos[glow, 2] = pos
            mujoco.mj_kinematics(self.model, self.data)  # the glow's pose follows at once

    def _rubric(self) -> RubricResult:
        state = self.task_state
        if state.demo.active:
            key: tuple[Any, ...] = ("demo",)
        else:
            filled = self._filled()
            key = (state.config, tuple(filled[s] for s in self.target.sequence),
                   state.turned_on, state.broken)
        cached = self._rubric_cache.get(key)
        if cached is None:
            cached = self._rubric_cache[key] = self._score(key)
        return cached

    def _score(self, key: tuple[Any, ...]) -> RubricResult:
        parts = dict.fromkeys(self.stage_names[1:5], 0.0)
        if key == ("demo",):
            return RubricResult(0.0, parts, 0, "demonstration", False)
        config_id, filled, turned_on, broken = key
        target = all_configs()[config_id]
        milestones = target.milestones
        done = [*filled, turned_on][: len(milestones)]
        n = 0
        while n < len(done) and done[n]:
            n += 1
        if broken is None:
            for name, ok in zip(milestones, done, strict=True):
                parts[name] = 1.0 / len(milestones) if ok else 0.0
        stage_name = milestones[n] if n < len(milestones) else "done"
        score = float(sum(parts.values()))
        return RubricResult(score, parts, self.stage_names.index(stage_name), stage_name,
                            n == len(milestones) and broken is None, broken)

    def _note_stage(self, result: RubricResult) -> None:
        path = ("demonstration",) * (self.mode == "one_shot") + self.target.milestones + ("done",)
        if result.stage_name not in path:
            return
        for name in path[1: path.index(result.stage_name) + 1]:
            if name not in self.stages_reached:
                self.stages_reached.append(name)

    def _hidden(self) -> np.ndarray:
        t = self.target
        h = np.zeros(len(self.hidden_names))
        h[LOADS.index(t.load)] = 1.0
        h[5 + (0 if t.middle is None else 1 + CONDUCTORS.index(t.middle))] = 1.0
        h[9 + CONDUCTORS.index(t.right)] = 1.0
        h[12] = float(t.order == "right_first")
        return h

    def _object_poses(self, bodies: np.ndarray | None = None) -> np.ndarray:
        poses = super()._object_poses(bodies)
        poses[:len(PARTS), 3:] = reduce_symmetry_rows(poses[:len(PARTS), 3:], SYMMETRY)
        # reduce_symmetry's product can round a unit component to 1 + 1e-16
        np.clip(poses[:, 3:], -1.0, 1.0, out=poses[:, 3:])
        return poses

    @property
    def instruction(self) -> str:
        return ONE_SHOT_INSTRUCTION if self.mode == "one_shot" else self.target.instruction

    def wrong_branch(self, stage: str, start: dict[str, Any]) -> str | None:
        """Circuit's rules (a wrong slot, a wrong component, a wrong order) are
        each the target, the memory of the demonstration in one-shot mode,
        decided wrong: a broken rule is a wrong branch."""
        return self.task_state.broken

    def _info(self, result: RubricResult) -> dict[str, Any]:
        return {**super()._info(result), "config": self.task_state.config,
                "phase": self._phase()}

    def _next_task(self, on: bool) -> tuple[str, str, str] | None:
        """What the assembly needs next: ``("place", slot, part)``,
        ``("press", control, control)`` or ``None`` when it is complete
        (``on``: whether the circuit has been turned on)."""
        target, contents = self.target, self.slot_contents()
        for slot in target.sequence:
            if contents[slot] is None:
                kind = target.slots[slot]
                free = [p for p in PARTS_OF_KIND[kind] if self.installed_slot(p) is None]
                if not free:
                    return None
                return ("place", slot, free[0])
        if target.control and not on:
            return ("press", target.control, target.control)
        return None

    # -------------------------------------------------------- demonstration
    def _demo_step(self) -> None:
        """One control step of the scripted hand (kinematic; see the docstring)."""
        demo = self.task_state.demo
        carried = self.hand_attached()
        if carried is not None:
            self._hand_carry(carried)
            return
        task = self._next_task(demo.on)
        hand = self.data.mocap_pos[self._hand_mocap].copy()
        if task is None:  # assembled: the hand goes back to where it started
            self._move_hand(_route(hand, np.array(HAND_REST), HAND_TRAVEL_Z, aligned=True))
            demo.done = bool(np.linalg.norm(self.data.mocap_pos[self._hand_mocap]
                                            - HAND_REST) < 1e-9)
            return
        kind, where, part = task
        if kind == "press":
            target = self.cap_top(where) - np.array([0, 0, PRESS_COMMAND])
            approach = target + np.array([0, 0, HAND_SLOW_ABOVE])
            if np.linalg.norm(hand - approach) < 1e-6 or hand[2] < approach[2] - 1e-6:
                self._move_hand(target, speed=HAND_PRESS_SPEED)
            else:
                self._move_hand(_route(hand, approach, HAND_TRAVEL_Z, aligned=True))
            if self.powered():
                demo.on = True
            return
        target = self.part_pos(part) + np.array(HAND_GRIP)
        self._move_hand(_route(hand, target, HAND_TRAVEL_Z, aligned=True))
        if np.linalg.norm(self.data.mocap_pos[self._hand_mocap] - target) < 1e-4:
            mujoco.mj_kinematics(self.model, self.data)
            self.welds.activate(_hand_weld(part))

    def _hand_carry(self, part: str) -> None:
        task = self._next_task(self.task_state.demo.on)
        slot = task[1] if task is not None and task[0] == "place" else None
        if slot is None:  # nothing needs it (not reached by the script): drop it in place
            self.welds.deactivate(_hand_weld(part))
            return
        m = self._hand_mocap
        hand = self.data.mocap_pos[m].copy()
        site, yaw = self._commanded_site(hand, self.data.mocap_quat[m], _hand_weld(part), part)
        target = self.socket_site(slot) + np.array([0, 0, RELEASE_GAP])
        yaw_err = -_wrap_quarter(yaw)
        aligned = abs(yaw_err) < YAW_TOLERANCE
        goal_site = _route(site, target, HAND_TRAVEL_Z - (hand[2] - site[2]), aligned=aligned)
        self._move_hand(hand + (goal_site - site), yaw_err)
        arrived = float(np.linalg.norm(site - target)) < 1e-4
        if arrived and aligned and float(np.linalg.norm(self.part_site(part) - target)) < 0.002:
            self.welds.deactivate(_hand_weld(part))

    def _move_hand(self, goal: np.ndarray, yaw_err: float = 0.0,
                   speed: float = HAND_SPEED) -> None:
        m = self._hand_mocap
        self.data.mocap_pos[m] = _step_towards(self.data.mocap_pos[m], goal,
                                               speed / self.control_hz)
        max_turn = HAND_ANG_SPEED / self.control_hz
        turn = float(np.clip(yaw_err, -max_turn, max_turn))
        if turn:
            self.data.mocap_quat[m] = quat_mul(_yaw_quat(turn), self.data.mocap_quat[m])

    def _start_robot_phase(self) -> None:
        """The scene reset between the demonstration and the robot phase."""
        state = self.task_state
        for i in range(len(PARTS)):
            self.data.eq_active[self._snap_eq[i]] = 0
            self.data.eq_active[self._hand_eq[i]] = 0
        state.demo = DemoState(active=False)
        state.switch_on = False
        state.cap_down = {"switch": False, "button": False}
        self.data.mocap_pos[self._hand_mocap] = PARKED_BELOW
        self.data.mocap_quat[self._hand_mocap] = (1, 0, 0, 0)
        for side in ARM_NAMES:
            for joint in self.grippers[side].finger_joints:
                self.data.joint(joint).qpos[0] = 0.0
        self._place_scene(state.layout)
        self.data.qacc_warmstart[:] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> np.ndarray:
        """Place the next part the target needs, then press its control.

        A function of the state alone, so it takes over from anywhere: an
        arm holding a part carries it to its slot if the target needs it
        next, else puts it back in its layout cell; with no part held, the
        arm on the part's side (left for x < 0) fetches the next part, or
        the arm on the control's side presses the control (the right arm
        for a control in M); the other arm parks. Moves: rise straight up
        to travel height, travel, go straight down. In the demonstration
        it returns zeros (actions are ignored)."""
        action = np.zeros(16, dtype=np.float32)
        state = self.task_state
        if state.demo.active:
            return action
        busy: str | None = None
        if state.broken is None and not self.result.success:
            busy = self._expert_work(action)
        for side in ARM_NAMES:
            if side != busy:
                self._arm_to(action, side, _route(self.mocap_pos(side), np.array(HOME[side]),
                                                  IDLE_Z, aligned=True), grip=1.0)
        return action

    def _expert_work(self, action: np.ndarray) -> str | None:
        """Fill ``action`` for the arm that works now; returns its side."""
        held = {side: self.holding(side) for side in ARM_NAMES}
        task = self._next_task(self.task_state.turned_on)
        for side, part in held.items():
            if part is not None:
                slot = None
                if task is not None and task[0] == "place" and (
                        KIND[part] == KIND[task[2]]):
                    slot = task[1]
                self._expert_carry(action, side, part, slot)
                return side
        if task is None:
            return None
        kind, _, part = task
        # Parts lie at least 6 cm from x = 0; an installed control (M or R)
        # may sit at x = 0, so the press switches sides only left of M.
        split_x = SLOT_X["L"] / 2 if kind == "press" else 0.0
        side = "left" if self.part_pos(part)[0] < split_x else "right"
        if kind == "press":
            self._expert_press(action, side, part)
        else:
            self._expert_fetch(action, side, part)
        return side

    def _expert_press(self, action: np.ndarray, side: str, control: str) -> None:
        """Push the control's cap down with the closed fingers. Fingers still
        closing (the arm that just installed the control) first wait 3 cm
        above the cap, so they close over it rather than around it."""
        p = self.mocap_pos(side)
        goal = self.cap_top(control) + np.array([0, 0, TIP_BELOW_PALM - PRESS_COMMAND])
        if self.opening(side) > FINGERS_CLOSED:
            hover = goal[2] + PRESS_COMMAND + 0.03
            goal = np.array([p[0], p[1], max(p[2], hover)])
        else:
            goal = _route(p, goal, MOCAP_TRAVEL_Z, aligned=True)
        self._arm_to(action, side, goal, grip=1.0)

    def _expert_fetch(self, action: np.ndarray, side: str, part: str) -> None:
        p = self.mocap_pos(side)
        goal = self.part_pos(part) + np.array([0, 0, GRASP_BELOW_PALM + GRASP_ABOVE_CENTRE])
        yaw_err = _wrap_quarter(self.part_yaw(part) - _yaw(self.mocap_quat(side)))
        aligned = abs(yaw_err) < YAW_TOLERANCE
        at_goal = float(np.linalg.norm(p - goal)) < 1e-4 and aligned
        grip = -1.0
        if at_goal:  # close; open again to retry if the fingers closed on nothing
            grip = 1.0 if self.opening(side) > 0.02 or self.commands[side].grip < 0 else -1.0
        self._arm_to(action, side, _route(p, goal, MOCAP_TRAVEL_Z, aligned), grip, yaw_err)

    def _expert_carry(self, action: np.ndarray, side: str, part: str,
                      slot: str | None) -> None:
        """Carry a held part to its socket (or, unneeded, back to its cell) and let go."""
        site_cmd, yaw_cmd = self._held_site(side, part)
        if slot is not None:
            target = self.socket_site(slot) + np.array([0, 0, RELEASE_GAP])
            yaw_err = -_wrap_quarter(yaw_cmd)
        else:
            x, y, _ = self.task_state.layout[part]
            target = np.array([x, y, TABLE_Z + RELEASE_GAP])
            yaw_err = 0.0
        aligned = abs(yaw_err) < YAW_TOLERANCE
        travel = MOCAP_TRAVEL_Z - (self.mocap_pos(side)[2] - site_cmd[2])
        goal_site = _route(site_cmd, target, travel, aligned)
        arrived = float(np.linalg.norm(site_cmd - target)) < 1e-4 and (
            float(np.linalg.norm(self.part_site(part) - target)) < 0.0025)
        grip = -1.0 if arrived and aligned else 1.0
        self._arm_to(action, side, self.mocap_pos(side) + (goal_site - site_cmd), grip,
                     yaw_err)

    def _held_site(self, side: str, part: str) -> tuple[np.ndarray, float]:
        """Where a held part's site and yaw are commanded to be: the arm's
        mocap target composed with the grasp weld's pose (no lag, no sag)."""
        return self._commanded_site(self.mocap_pos(side), self.mocap_quat(side),
                                    grasp_weld(side, part), part)

    def _commanded_site(self, pos: np.ndarray, quat: np.ndarray, weld: str,
                        part: str) -> tuple[np.ndarray, float]:
        """A welded part's site position and yaw when its weld's body1 is at
        ``pos``, ``quat`` and the weld holds exactly."""
        rel_pos, rel_quat = self.welds.relpose(weld)
        q = np.asarray(quat, dtype=float)
        part_quat = quat_mul(q, rel_quat)
        site_local = self.model.site_pos[self._part_site[PARTS.index(part)]]
        offset = np.empty(3)
        mujoco.mju_rotVecQuat(offset, site_local, part_quat)
        centre = np.empty(3)
        mujoco.mju_rotVecQuat(centre, rel_pos, q)
        return np.asarray(pos, dtype=float) + centre + offset, _yaw(part_quat)

    def _arm_to(self, action: np.ndarray, side: str, goal: np.ndarray, grip: float,
                yaw_err: float = 0.0) -> None:
        """One arm's action: move its mocap target towards ``goal`` at the
        expert's speed, turn it by ``yaw_err`` (clipped to a step) and keep
        it upright."""
        k = 8 * ARM_NAMES.index(side)
        p = self.mocap_pos(side)
        action[k:k + 3] = (_step_towards(p, goal, EXPERT_SPEED / self.control_hz) - p) / (
            MAX_SPEED / self.control_hz)
        max_turn = MAX_ANG_SPEED / self.control_hz
        q = self.mocap_quat(side)
        want = _yaw_quat(_yaw(q) + float(np.clip(yaw_err, -max_turn, max_turn)))
        err = quat_mul(want, np.array([q[0], -q[1], -q[2], -q[3]]))
        rot = np.empty(3)
        mujoco.mju_quat2Vel(rot, err, 1.0)
        action[k + 3:k + 6] = np.clip(rot / max_turn, -1.0, 1.0)
        action[k + 6] = grip


# ---------------------------------------------------------------- helpers
def _snap_weld(part: str, slot: str) -> str:
    return f"snap_{part}_{slot}"


def _hand_weld(part: str) -> str:
    return f"hand_{part}"


def _yaw(q: np.ndarray) -> float:
    w, x, y, z = (float(v) for v in q)
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])


def _wrap_quarter(angle: float) -> float:
    """An angle modulo a quarter turn, in [-45, 45) degrees."""
    q = math.pi / 2
    return (angle + q / 2) % q - q / 2


def _route(p: np.ndarray, target: np.ndarray, travel_z: float, aligned: bool) -> np.ndarray:
    """The next waypoint from ``p`` to ``target``: straight down (or up) once
    above it (and, before starting down, ``aligned``), else rise straight up
    to ``travel_z``, else travel level to above it."""
    above = float(np.hypot(*(p[:2] - target[:2]))) <= XY_TOLERANCE
    if above and (aligned or p[2] < travel_z - 1e-3):
        return target.copy()
    if p[2] < travel_z - 1e-3 and not above:
        return np.array([p[0], p[1], travel_z])
    return np.array([target[0], target[1], travel_z])


def _step_towards(p: np.ndarray, goal: np.ndarray, step: float) -> np.ndarray:
    delta = goal - p
    dist = float(np.linalg.norm(delta))
    if dist > step + LANDING:  # else land exactly on the goal
        delta *= step / dist
    return p + delta


def _draw_layout(rng: np.random.Generator) -> dict[str, tuple[float, float, float]]:
    cells = rng.permutation(len(CELLS_X) * len(CELLS_Y))[: len(PARTS)]
    jitter = rng.uniform(-CELL_JITTER, CELL_JITTER, size=(len(PARTS), 2))
    yaw = rng.uniform(-YAW_RANGE, YAW_RANGE, size=len(PARTS))
    return {part: (CELLS_X[int(c) % 6] + float(j[0]), CELLS_Y[int(c) // 6] + float(j[1]),
                   float(a))
            for part, c, j, a in zip(PARTS, cells, jitter, yaw, strict=True)}


def _add_component(root: mjcf.RootElement, name: str, kind: str,
                   xy: tuple[float, float]) -> None:
    """A component: a square base on a freejoint (its origin at the base's
    centre, its insertion site at the bottom face) and its feature on top."""
    body = root.worldbody.add("body", name=name, pos=(*xy, TABLE_Z + BASE_HALF[2]))
    body.add("freejoint", name=f"{name}_free")
    body.add("geom", name=name, type="box", size=BASE_HALF, rgba=_RGBA[kind], mass=0.04)
    body.add("site", name=f"{name}_site", pos=(0, 0, -BASE_HALF[2]), size=(0.003,),
             rgba=(1, 1, 0, 0))
    top = BASE_HALF[2]
    visual = {"contype": 0, "conaffinity": 0, "mass": 0.001}
    if kind in _BULB:
        dark, _ = _LIGHT_RGBA[kind]
        root.asset.add("material", name=f"{name}_bulb", rgba=dark, emission=0.0)
        body.add("geom", name=f"{name}_bulb", type="sphere", size=(_BULB[kind],),
                 pos=(0, 0, top), material=f"{name}_bulb", **visual)
    elif kind == "motor":
        rotor = body.add("body", name="motor_rotor", pos=(0, 0, top))
        hinge = rotor.add("joint", name="motor_rotor_hinge", type="hinge", axis=(0, 0, 1),
                          damping=0.001, armature=0.0005)
        rotor.add("geom", type="cylinder", size=(0.004, 0.003), pos=(0, 0, 0.003),
                  rgba=(0.2, 0.2, 0.2, 1), **visual)
        rotor.add("geom", type="box", size=(0.013, 0.0025, 0.0015), pos=(0, 0, 0.006),
                  rgba=(0.9, 0.5, 0.1, 1), **visual)
        root.actuator.add("velocity", name="motor_rotor_drive", joint=hinge, kv=0.002,
                          ctrlrange=(0, 2 * ROTOR_SPEED), forcerange=(-0.05, 0.05))
    elif kind == "wire":
        body.add("geom", type="box", size=(0.013, 0.004, 0.001), pos=(0, 0, top + 0.001),
                 rgba=(0.85, 0.85, 0.9, 1), **visual)
    else:
        cap = body.add("body", name=f"{kind}_cap", pos=(0, 0, top + CAP_HALF), gravcomp=1)
        slide = cap.add("joint", name=f"{kind}_cap_slide", type="slide", axis=(0, 0, 1),
                        range=(-CAP_TRAVEL, 0), limited=True, damping=0.3, armature=0.001)
        shape = ({"type": "box", "size": (0.008, 0.008, CAP_HALF)} if kind == "switch"
                 else {"type": "cylinder", "size": (0.008, CAP_HALF)})
        cap.add("geom", name=f"{kind}_cap", rgba=(0.9, 0.9, 0.9, 1) if kind == "switch"
                else (0.85, 0.1, 0.1, 1), mass=0.003, contype=1 | _COLLIDE_CAPS,
                conaffinity=1 | _COLLIDE_CAPS, **shape)
        root.actuator.add("position", name=f"{kind}_cap_spring", joint=slide, kp=40,
                          ctrlrange=(-CAP_TRAVEL, 0))


def _add_hand(root: mjcf.RootElement) -> None:
    """The demonstration's scripted hand: a mocap body whose origin is its
    fingertip. Only the finger collides, and only with the caps."""
    hand = root.worldbody.add("body", name="hand", mocap=True, pos=PARKED_BELOW)
    skin = (0.93, 0.74, 0.6, 1)
    hand.add("geom", name="hand_finger", type="capsule", fromto=(0, 0, 0.007, 0, 0, 0.06),
             size=(0.007,), rgba=skin, contype=_COLLIDE_CAPS, conaffinity=_COLLIDE_CAPS)
    hand.add("geom", name="hand_palm", type="box", size=(0.04, 0.05, 0.014),
             pos=(0, -0.02, 0.075), rgba=skin, contype=0, conaffinity=0)
    hand.add("geom", name="hand_thumb", type="capsule", fromto=(0.03, -0.03, 0.07, 0.05,
                                                                -0.01, 0.035),
             size=(0.008,), rgba=skin, contype=0, conaffinity=0)


# ----------------------------------------------------------- perturbation
def remove_component(env: CircuitEnv) -> bool:
    """Take out the component the robot installed last and put it back in
    its layout cell, at rest. Returns whether it undid an install."""
    state = env.task_state
    if state.demo.active:
        return False
    installed = [(p, s) for p, s in state.installs if env.installed_slot(p) == s]
    if not installed:
        return False
    part, slot = installed[-1]
    env.snaps[(part, slot)].release(env)
    x, y, yaw = state.layout[part]
    set_free_pose(env.model, env.data, part, (x, y, TABLE_Z + BASE_HALF[2]), _yaw_quat(yaw))
    mujoco.mj_forward(env.model, env.data)
    env._refresh_indicators()
    return True


CircuitEnv.hooks = {
    "remove_component": Hook(
        "remove_component", remove_component,
        PerturbationSchedule("remove_component", after_stage="place_second", delay_s=1.0),
        "takes out the component installed last and puts it back in its layout cell",
    ),
}

if CIRCUIT.n_configs != N_CONFIGS:  # pragma: no cover - a table/spec mismatch
    raise ConfigError(f"CIRCUIT spec says {CIRCUIT.n_configs} configs, the table has "
                      f"{N_CONFIGS}")

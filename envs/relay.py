"""Relay-v0: the small aliased task that tests and smoke runs learn in minutes.

Read top to bottom: constants, the MJCF build, the named physics accessors,
the task logic and rubric, the scripted expert, the perturbation hook.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import mujoco
import numpy as np
from dm_control import mjcf

from ltbench.core.types import TaskSpec
from ltbench.envs.base import MAX_ANG_SPEED, MAX_SPEED, LtbenchEnv
from ltbench.envs.perturbation import Hook, PerturbationSchedule
from ltbench.envs.rubric import PrefixRubric, RubricResult
from ltbench.envs.scene import TABLE_Z, TIP_BELOW_PALM, add_grippers, build_arena, compile_model
from ltbench.envs.specs import RELAY

PAD_HALF = (0.035, 0.035, 0.008)
BUTTON_SIZE = (0.028, 0.008)
PAD_TOP = TABLE_Z + 0.03
"""Height of the pads' and the button's top faces at rest."""
TRAVEL = 0.012
"""How far a pad or the button can be pushed down."""
PRESS_DEPTH = 0.005
"""A push at least this deep is a tap (at ``tolerance_scale`` 1)."""
RELEASE_DEPTH = 0.002
"""A pad must come back above this depth before it can be tapped again."""
COMMAND_DEPTH = 0.009
"""How far below the rest height the expert drives the fingertips."""
HOVER = 0.06
"""Height of the fingertips above the pads while the expert travels."""
APPROACH_BACK = 0.03
"""The expert descends on a slant from this far beside a target and rises
straight up, so the way down and the way up are apart except at the bottom."""
APPROACH_SIDE = {"pad_a": -1.0, "pad_b": 1.0, "button": -1.0}
"""Pad A and the button are approached from the front (-y), pad B from
behind (+y): the legs A to B and B to A then run 3 cm apart instead of
crossing halfway."""
EXPERT_SPEED = 0.08
"""The expert's speed in m/s."""
ARRIVAL_TOLERANCE = 0.001
"""The expert lands exactly on a waypoint once within one step plus this, and
counts itself arrived within this (room for its action noise)."""
EVENTS = ("pad_a", "pad_b", "pad_a", "button")
MILESTONE_VALUES = (0.25, 0.5, 0.75, 1.0)
PARKED_LEFT = (-0.45, -0.3)


@dataclass
class RelayState:
    """Everything Relay keeps per episode, besides the simulator."""

    layout: dict[str, np.ndarray] = field(default_factory=dict)
    done: list[str] = field(default_factory=list)
    pressed: dict[str, bool] = field(default_factory=dict)
    broken: str | None = None


class RelayEnv(LtbenchEnv):
    """Tap pad A, then pad B, then pad A again, then press the button.

    ## Description
    One gripper (the right one; the left stays parked) works on three
    spring-loaded targets on the table: two identical pads, A and B, and a red
    button. A pad looks the same before and after it is tapped. So when the
    gripper rises from pad A it cannot tell from what it sees whether it has
    already tapped B: only memory of the tap on B, about 8 s earlier for the
    expert, says whether to go to B or to the button.

    ## Action Space
    The framework's 16-dimensional action (``ltbench.envs.base``). Only the right arm's
    translation matters; the fingers start closed.

    ## Observation Space
    The framework's observation. ``objects`` rows, in order: ``pad_a``,
    ``pad_b``, ``button`` (position of the top-face centre's body, quaternion,
    visible flag); a pushed pad's z drops with it. ``hidden`` (privileged):
    four flags, one per event done in order (A, B, A again, button).
    Instruction: ``"tap pad A, then pad B, then pad A again, then press the
    button"``.

    ## Rubric
    +0.25 for each correct event in order: ``tap_a`` 0.25, ``tap_b`` 0.5,
    ``tap_a_again`` 0.75, ``press_button`` 1.0. A tap is a push at least
    ``PRESS_DEPTH`` (5 mm) deep, divided by ``tolerance_scale``; a pad counts
    again only after it rose back within 2 mm of rest. A wrong tap (B first,
    A or B out of turn) or an early button press breaks the rule: the episode
    ends and keeps the score it had.

    ## Aliasing
    The aliased decision points are the timesteps around the gripper rising
    straight up from pad A: after the first tap the expert goes to B (stage
    ``tap_b``), after the second to the button (stage ``press_button``), and
    the two observations match to within micrometres. The stage probe's
    aliased stage pairs are (``tap_b``, ``press_button``) and, on the way down
    onto A, (``tap_a``, ``tap_a_again``). One smaller aliasing is inherent
    to any tap: at its bottom, the last steps down and the first steps up
    come within the audit's 5 mm (at 30 Hz a step is 2.7 mm), and the
    expert's next half-second chunks differ by about 0.28 in action units
    (the audit counts them; they vanish with ``hidden``, which flips at the
    tap). A memoryless policy completes at
    most about a quarter of its episodes (it must guess B, then the button,
    from the same observation); a policy with memory, all of them.

    ## Starting State
    From ``np_random``: pad A in a 16 x 10 cm area, pad B about 30 cm to its
    left, the button about 28 cm to its right (each with a few cm of
    jitter), and the right gripper 20 cm in front of A and 4 to 12 cm to its
    left, at travel height. The layout keeps the expert's paths from
    crossing: it approaches pad A and the button from the front and pad B
    from behind, descending on a slant and rising straight up.

    ## Episode End
    Success after the button press, or a broken rule. The time limit (32 s
    of simulated time, at every control rate) truncates. The expert needs about 20 s.

    ## Perturbations
    ``push_gripper``: moves the right gripper's target 6 cm in a random
    horizontal direction. Default schedule: 0.5 s after stage
    ``tap_a_again`` begins (on the way back from B). It undoes no event:
    recovered when the next event is done.

    ## Arguments
    Those of ``LtbenchEnv`` (``obs_mode``, ``control_hz``,
    ``tolerance_scale``, ``image_size``, ``perturbations``); one mode,
    ``language``, and one configuration.

    ## Version History
    - v0: first version.
    """

    task: ClassVar[TaskSpec] = RELAY
    task_id: ClassVar[str] = RELAY.id
    object_names: ClassVar[tuple[str, ...]] = ("pad_a", "pad_b", "button")
    stage_names: ClassVar[tuple[str, ...]] = (
        "tap_a", "tap_b", "tap_a_again", "press_button", "done"
    )
    hidden_names: ClassVar[tuple[str, ...]] = ("tap_a", "tap_b", "tap_a_again", "press_button")
    aliased_stage_pairs: ClassVar[tuple[tuple[str, str], ...]] = (
        ("tap_b", "press_button"), ("tap_a", "tap_a_again"),
    )
    leak_object: ClassVar[tuple[str, int]] = ("pad_b", 2)
    """The coordinate the stage probe's planted-leak control offsets (pad B's z)."""
    task_state: RelayState
    _rubric_cache: ClassVar[dict[tuple[int, str | None], RubricResult]] = {}
    """Rubric results by (events done, broken rule): the rubric is a pure
    function of the two, so it is computed once per distinct value."""

    def __init__(self, render_mode: str | None = None, **kwargs: Any) -> None:
        super().__init__(render_mode, **kwargs)
        self._press_qpos = {name: int(self.model.joint(f"{name}_press").qposadr[0])
                            for name in self.object_names}

    # ------------------------------------------------------------------ build
    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, Any]]:
        root = build_arena("relay", self.timestep)
        for name, rgba in (("pad_a", (0.2, 0.45, 0.8, 1)), ("pad_b", (0.2, 0.45, 0.8, 1)),
                           ("button", (0.85, 0.15, 0.1, 1))):
            _add_press_target(root, name, rgba, round_=name == "button")
        z = PAD_TOP + HOVER + TIP_BELOW_PALM
        grippers = add_grippers(root, {"left": (*PARKED_LEFT, z), "right": (0.3, -0.2, z)})
        return compile_model(root), grippers

    # ------------------------------------------------------------- accessors
    def press_depth(self, name: str) -> float:
        """How far a pad (or the button) is pushed down, in metres."""
        return -self.views.qpos[self._press_qpos[name]]

    def target_xy(self, name: str) -> np.ndarray:
        return self.task_state.layout[name].copy()

    # ------------------------------------------------------------- task logic
    def _initialize_episode(self, options: dict[str, Any]) -> None:
        rng = self.np_random
        a = np.array([rng.uniform(-0.08, 0.08), rng.uniform(0.0, 0.1)])
        b = a + np.array([-0.30 + rng.uniform(-0.03, 0.03), rng.uniform(-0.06, 0.06)])
        button = a + np.array([0.28 + rng.uniform(-0.03, 0.03), rng.uniform(-0.06, 0.06)])
        layout = {"pad_a": a, "pad_b": b, "button": button}
        for name, xy in layout.items():
            self.model.body(name).pos[:2] = xy
        start = a + np.array([rng.uniform(-0.12, -0.04), -0.2 + rng.uniform(-0.03, 0.03)])
        z = PAD_TOP + HOVER + TIP_BELOW_PALM
        self.place_gripper("right", (*start, z))
        self.place_gripper("left", (*PARKED_LEFT, z))
        self.task_state = RelayState(layout=layout, pressed=dict.fromkeys(layout, False))

    def _after_control_step(self) -> None:
        state = self.task_state
        threshold = PRESS_DEPTH / self.tolerance_scale
        for name in self.object_names:
            depth = self.press_depth(name)
            if state.pressed[name]:
                state.pressed[name] = depth > RELEASE_DEPTH
                continue
            if depth < threshold:
                continue
            state.pressed[name] = True
            if state.broken is not None or len(state.done) == len(EVENTS):
                continue
            expected = EVENTS[len(state.done)]
            if name == expected:
                state.done.append(name)
            else:
                state.broken = f"{name} pressed when {expected} was next"

    def _rubric(self) -> RubricResult:
        key = (len(self.task_state.done), self.task_state.broken)
        cached = self._rubric_cache.get(key)
        if cached is None:
            rubric = PrefixRubric(list(zip(self.hidden_names, MILESTONE_VALUES, strict=True)))
            for milestone in self.hidden_names[: key[0]]:
                rubric.reach(milestone)
            cached = self._rubric_cache[key] = rubric.result(self.stage_names, key[1])
        return cached

    def _hidden(self) -> np.ndarray:
        n = len(self.task_state.done)
        return np.array([float(i < n) for i in range(len(EVENTS))])

    @property
    def instruction(self) -> str:
        return "tap pad A, then pad B, then pad A again, then press the button"

    def wrong_branch(self, stage: str, start: dict[str, Any]) -> str | None:
        """Every rule of Relay is the order of the taps and the press, so a
        broken rule is the aliased decision (B or the button next) taken wrong."""
        return self.task_state.broken

    # ----------------------------------------------------------------- expert
    def expert_action(self) -> np.ndarray:
        """Go to the next target's approach point, slant down onto it, rise
        straight up. A function of the state alone, so it takes over from
        anywhere."""
        action = np.zeros(16, dtype=np.float32)
        action[14] = 1.0  # right fingers closed
        done = len(self.task_state.done)
        if done >= len(EVENTS) or self.task_state.broken is not None:
            return action
        p = self.mocap_pos("right")
        xy = self.task_state.layout[EVENTS[done]]
        hover_z = PAD_TOP + HOVER + TIP_BELOW_PALM
        press = np.array([xy[0], xy[1], PAD_TOP - COMMAND_DEPTH + TIP_BELOW_PALM])
        side = APPROACH_SIDE[EVENTS[done]]
        approach = np.array([xy[0], xy[1] + side * APPROACH_BACK, hover_z])
        arrived = float(np.linalg.norm(p - approach)) < ARRIVAL_TOLERANCE
        descending = p[2] < hover_z - 1e-4 and _distance_to_segment(p, approach, press) < 0.004
        if arrived or descending:
            goal = press
        elif p[2] < hover_z - 0.002:
            goal = np.array([p[0], p[1], hover_z])
        else:
            goal = approach
        step = EXPERT_SPEED / self.control_hz
        delta = goal - p
        dist = float(np.linalg.norm(delta))
        if dist > step + ARRIVAL_TOLERANCE:  # else land exactly on the goal
            delta *= step / dist
        action[8:11] = delta / (MAX_SPEED / self.control_hz)
        # Turn a tilted gripper back upright (a pushed or random start).
        q = self.data.mocap_quat[self.model.body("right_mocap").mocapid[0]]
        upright = np.empty(3)
        mujoco.mju_quat2Vel(upright, np.array([q[0], -q[1], -q[2], -q[3]]), 1.0)
        action[11:14] = np.clip(upright / (MAX_ANG_SPEED / self.control_hz), -1.0, 1.0)
        return action


def _distance_to_segment(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / float(np.dot(ab, ab)), 0.0, 1.0))
    return float(np.linalg.norm(p - (a + t * ab)))


def _add_press_target(root: mjcf.RootElement, name: str, rgba: tuple[float, ...],
                      round_: bool) -> None:
    """A spring-loaded pad on a fixed base; the pad's body sits at its top face."""
    base = root.worldbody.add("body", name=f"{name}_base", pos=(0, 0, TABLE_Z))
    base.add("geom", type="box", size=(0.045, 0.045, 0.006), pos=(0, 0, 0.006),
             rgba=(0.3, 0.3, 0.3, 1))
    body = base.add("body", name=name, pos=(0, 0, PAD_TOP - TABLE_Z), gravcomp=1)
    body.add("joint", name=f"{name}_press", type="slide", axis=(0, 0, 1), range=(-TRAVEL, 0),
             stiffness=300, springref=0, damping=4, armature=0.01, limited=True)
    half_h = PAD_HALF[2]
    if round_:
        body.add("geom", type="cylinder", size=(BUTTON_SIZE[0], half_h), pos=(0, 0, -half_h),
                 rgba=rgba, mass=0.05, contype=2, conaffinity=2)
    else:
        body.add("geom", type="box", size=PAD_HALF, pos=(0, 0, -half_h), rgba=rgba, mass=0.05,
                 contype=2, conaffinity=2)


def push_gripper(env: RelayEnv) -> bool:
    """Move the right gripper's target 6 cm in a random horizontal direction."""
    angle = float(env.np_random.uniform(0, 2 * np.pi))
    m = env.model.body("right_mocap").mocapid[0]
    env.data.mocap_pos[m, :2] += 0.06 * np.array([np.cos(angle), np.sin(angle)])
    return False


RelayEnv.hooks = {
    "push_gripper": Hook(
        "push_gripper", push_gripper,
        PerturbationSchedule("push_gripper", after_stage="tap_a_again", delay_s=0.5),
        "moves the right gripper's target 6 cm in a random horizontal direction",
    ),
}

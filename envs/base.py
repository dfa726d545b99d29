"""The environment framework every ltbench task is built on.

:class:`LtbenchEnv` implements gymnasium's contract once: the 16-dimensional
bimanual action, the ``Dict`` observation with its visibility model and
``obs_mode`` variants, headless rendering from the four cameras, grasp welds,
perturbation hooks with their ``fired``/``recovered`` record, the
expert-prefix option, saving and restoring simulator states, and the scale
knobs (``control_hz``, ``tolerance_scale``, ``image_size``). A task subclass
supplies its scene, its layout, its event logic, its rubric, its hidden state
and its scripted expert.

Action (``Box(-1, 1, (16,), float32)``): per arm, left then right,
``[dx, dy, dz, droll, dpitch, dyaw, grip, trigger]``. Translations are scaled
by ``MAX_SPEED / control_hz`` metres, rotations by ``MAX_ANG_SPEED /
control_hz`` radians (world frame) and move the arm's mocap target, which
the gripper follows through a stiff weld. ``grip`` sets the finger opening
from fully open (-1) to closed (+1); ``trigger > 0`` presses a held drill's
trigger. Values outside [-1, 1] are clipped; NaN or inf raise ``ValueError``
naming the bad indices; a wrong shape raises ``ValueError``.

Observation (``Dict``), in ``obs_mode="state"``:

- ``proprio`` (2, 9): per arm (left, right) the palm position (x, y, z in
  metres), orientation (quaternion w, x, y, z), finger opening (metres) and
  holding flag (1 while a grasp weld is active);
- ``objects`` (n, 8): per object, in the task's documented order, the
  observed position and quaternion and a ``visible`` flag; an object no
  camera sees reports zeros and ``visible = 0``;
- ``instruction``: the task's instruction text;
- ``phase``: 0 while the robot acts, 1 during a demonstration.

``obs_mode="rgb"`` replaces ``objects`` with ``rgb_<camera>`` images
(``image_size`` square, uint8) for the cameras ``top``, ``bottom``,
``left_wrist`` and ``right_wrist``; ``"state+rgb"`` has both;
``"privileged"`` adds ``hidden`` (the task's hidden state) and ``stage``
(the stage index) to the state observation.
"""

from __future__ import annotations

import copy
import math
import string
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, ClassVar

import gymnasium as gym
import mujoco
import numpy as np
from gymnasium import spaces

from ltbench.core.errors import ActionError, ConfigError, UnknownNameError
from ltbench.core.types import ACTION_DIM, ARM_NAMES, CAMERAS, OBS_MODES, TaskSpec
from ltbench.envs.mechanics import Welds
from ltbench.envs.perturbation import Hook, PerturbationRunner, resolve_schedules
from ltbench.envs.rubric import RubricResult
from ltbench.envs.scene import (
    MAX_OPENING,
    TABLE_HALF,
    TABLE_Z,
    TIP_BELOW_PALM,
    GripperModel,
    euler_delta_quat,
    quat_mul,
)
from ltbench.envs.views import DataViews
from ltbench.envs.visibility import Visibility

MAX_SPEED = 0.15
"""Largest mocap speed in m/s (an action of 1 on one axis)."""
MAX_ANG_SPEED = 1.5
"""Largest mocap angular speed in rad/s."""
GRASP_RADIUS = 0.025
"""A part is grasped when its centre is this close to the grasp site as the fingers close."""
WORKSPACE_LOW = np.array([-TABLE_HALF[0], -TABLE_HALF[1] - 0.05, TABLE_Z + TIP_BELOW_PALM - 0.004])
WORKSPACE_HIGH = np.array([TABLE_HALF[0], TABLE_HALF[1], TABLE_Z + 0.55])
_WORK_LOW, _WORK_HIGH = WORKSPACE_LOW.tolist(), WORKSPACE_HIGH.tolist()
CAMERA_NAMES = {"top": "top", "bottom": "bottom", "left_wrist": "left/wrist",
                "right_wrist": "right/wrist"}
INSTRUCTION_CHARSET = string.ascii_letters + string.digits + " ,.;:'-()"
PROPRIO_DIM = 9
OBJECT_DIM = 8
POSITION_BOUND = 5.0
"""Observed positions are clipped to this many metres from the origin (the
table is 1.2 m wide; only a part thrown off the table gets near it)."""
_POSE_HIGH = [POSITION_BOUND] * 3 + [1.0] * 4
PROPRIO_LOW = np.array([-POSITION_BOUND] * 3 + [-1.0] * 4 + [-0.005, 0.0])
PROPRIO_HIGH = np.array([*_POSE_HIGH, MAX_OPENING + 0.005, 1.0])
"""The finger opening's bounds leave 5 mm for soft joint limits."""
OBJECT_LOW = np.array([-POSITION_BOUND] * 3 + [-1.0] * 4 + [0.0])
OBJECT_HIGH = np.array([*_POSE_HIGH, 1.0])
_OPENING_LOW, _OPENING_HIGH = float(PROPRIO_LOW[7]), float(PROPRIO_HIGH[7])
_UNSEEN_ROW = [0.0] * OBJECT_DIM


@dataclass
class ArmCommand:
    """What the last action asked of one arm."""

    grip: float = 1.0
    trigger: bool = False


SB3_RAW_ENV_HINT = (
    "an ltbench observation holds the instruction as text, which stable-baselines3 cannot "
    "take: wrap the env in ltbench.core.wrappers.FlattenForSB3 (one Box, or a Dict of the state "
    "and the images), or keep array keys only with gymnasium.wrappers.FilterObservation(env, "
    "['objects', 'phase', 'proprio'])")


class InstructionSpace(spaces.Text):
    """The instruction's space: gymnasium's ``Text``, which has no shape.

    Stable-baselines3 asks every observation key for its shape and, given
    ``None``, fails deep inside its vector env with "'NoneType' object is
    not iterable". Asked by stable-baselines3, this space says instead what
    to do (:data:`SB3_RAW_ENV_HINT`); to everyone else its shape is ``None``.
    """

    @property
    def shape(self) -> tuple[int, ...] | None:
        caller = sys._getframe(1).f_globals.get("__name__", "")
        if caller.startswith("stable_baselines3"):
            raise TypeError(SB3_RAW_ENV_HINT)
        return None


class LtbenchEnv(gym.Env[dict[str, Any], np.ndarray]):
    """Base class of the ltbench tasks (see the module docstring for the spec)."""

    metadata: dict[str, Any] = {"render_modes": ["rgb_array"], "render_fps": 30}  # noqa: RUF012

    task: ClassVar[TaskSpec | None] = None
    """The registry entry: its ``episode_seconds`` is the episode's time limit
    (an env without one, a test scene, has no limit of its own)."""
    task_id: ClassVar[str]
    object_names: ClassVar[tuple[str, ...]]
    stage_names: ClassVar[tuple[str, ...]]
    """Stage names in order; the last one is the finished state."""
    hidden_names: ClassVar[tuple[str, ...]]
    modes: ClassVar[tuple[str, ...]] = ("language",)
    graspable: ClassVar[tuple[str, ...]] = ()
    """Bodies the grippers can grasp (a weld per arm and part is declared)."""
    timestep: ClassVar[float] = 0.002
    hooks: ClassVar[dict[str, Hook]] = {}
    instruction_max_length: ClassVar[int] = 128

    def __init__(
        self,
        render_mode: str | None = None,
        *,
        obs_mode: str = "state",
        mode: str = "language",
        control_hz: float = 30,
        tolerance_scale: float = 1.0,
        image_size: int = 64,
        render_size: tuple[int, int] = (240, 320),
        perturbations: Sequence[Any] | None = None,
    ) -> None:
        if obs_mode not in OBS_MODES:
            raise UnknownNameError("obs_mode", obs_mode, OBS_MODES)
        if mode not in self.modes:
            raise UnknownNameError("mode", mode, self.modes, where=self.task_id)
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise UnknownNameError("render_mode", render_mode, self.metadata["render_modes"])
        substeps = round(1.0 / (control_hz * self.timestep)) if control_hz > 0 else 0
        if substeps < 1:
            raise ConfigError(
                f"control_hz must be in (0, {1 / self.timestep:g}] for timestep "
                f"{self.timestep}; got {control_hz}"
            )
        if not 0.5 <= tolerance_scale <= 4.0:
            raise ConfigError(f"tolerance_scale must be in [0.5, 4], got {tolerance_scale}")
        if not 16 <= image_size <= 512:
            raise ConfigError(f"image_size must be in [16, 512], got {image_size}")
        self.render_mode = render_mode
        self.obs_mode, self.mode = obs_mode, mode
        self.control_hz = float(control_hz)
        self.n_substeps = substeps
        self.tolerance_scale = float(tolerance_scale)
        self.image_size = int(image_size)
        self.render_size = render_size
        self.metadata = {**self.metadata, "render_fps": round(self.control_hz)}
        self.max_episode_steps: int | None = (
            None if self.task is None else self.task.max_episode_steps(self.control_hz))
        """The time limit in control steps: the task's simulated seconds at
        this control rate. The env truncates there itself (as dm_control
        does), so ``gym.make``, ``gym.make_vec`` and Minari's
        ``recover_environment`` end an episode where ``ltbench.make`` does,
        at every rate. It counts from the episode's first step: the steps of
        a reset's expert prefix count too."""
        self._default_perturbations = resolve_schedules(perturbations, self.hooks)

        self.model, self.grippers = self._build_model()
        # The substeps fill one control period exactly (17 x 1.96 ms at 30 Hz).
        self.model.opt.timestep = 1.0 / (self.control_hz * substeps)
        self.data = mujoco.MjData(self.model)
        self.welds = Welds(self.model, self.data)
        self._eq_data0 = self.welds.state()
        self._body_pos0 = self.model.body_pos.copy()
        self._ids = _Ids(self.model, self.grippers, self.object_names, self.graspable)
        self._grasp_eq = {side: tuple((part, self.welds.id(grasp_weld(side, part)))
                                      for part in self.graspable) for side in ARM_NAMES}
        """Per arm, (part, equality id) of its grasp welds, in ``graspable`` order."""
        self._holdings_of: tuple[bytes | None, dict[str, str | None]] = (None, {})
        """The welds' flags and :meth:`_holdings` for them."""
        self.views = DataViews(self.data)
        """Number-at-a-time access to ``data`` (``ltbench.envs.views``)."""
        self._arms = [_Arm(side, self._ids, self.data) for side in ARM_NAMES]
        self._parts = [(part, self._ids.part[part]) for part in self.graspable]
        """(name, body id) of each graspable part, in ``graspable`` order."""
        self._object_bodies = np.array([self._ids.object[n] for n in self.object_names], np.intp)
        self.visibility = Visibility(self.model, [CAMERA_NAMES[c] for c in CAMERAS],
                                     self._object_bodies.tolist())
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}

        self.action_space = spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32)
        self.observation_space = self._make_observation_space()
        self._obs_keys = frozenset(self.observation_space.spaces)
        self._observes_objects = "objects" in self._obs_keys

        self.commands = {side: ArmCommand() for side in ARM_NAMES}
        self._hold_reach = dict.fromkeys(ARM_NAMES, 0.0)
        """Per arm, how far a held part reaches below the fingertips: the
        arm's lowest target rises by as much, so a held part (a drill) is not
        pushed through the table."""
        self.step_count = 0
        self.stages_reached: list[str] = []
        self.prefix_trajectory: dict[str, list[Any]] = {"observations": [], "actions": []}
        self._perturb = PerturbationRunner([], self.control_hz)
        self._result: RubricResult | None = None
        self._takeover_start: dict[str, Any] = {}

    # ----------------------------------------------------------------- task API
    def _build_model(self) -> tuple[mujoco.MjModel, dict[str, GripperModel]]:
        raise NotImplementedError

    def _initialize_episode(self, options: dict[str, Any]) -> None:
        """Lay out the scene from ``self.np_random`` and reset the task state."""
        raise NotImplementedError

    def _after_control_step(self) -> None:
        """Task logic after physics: events, attachments, rules."""
        raise NotImplementedError

    def _after_reset(self) -> None:
        """Task logic once the episode's layout is simulated (``mj_forward``
        has run): e.g. snap parts that start installed."""

    def _rubric(self) -> RubricResult:
        raise NotImplementedError

    def _hidden(self) -> np.ndarray:
        raise NotImplementedError

    def _object_poses(self, bodies: np.ndarray | None = None) -> np.ndarray:
        """(n, 7) true poses (position, quaternion) of the objects' bodies
        (``bodies``: :meth:`_observed_bodies`, when the caller has them).

        Tasks with symmetric bodies override this to report orientation
        modulo the symmetry."""
        if bodies is None:
            bodies = self._observed_bodies()
        return np.concatenate([self.data.xpos.take(bodies, 0), self.data.xquat.take(bodies, 0)],
                              axis=1)

    def expert_action(self) -> np.ndarray:
        """The scripted expert's action for the current state (privileged)."""
        raise NotImplementedError

    @property
    def instruction(self) -> str:
        raise NotImplementedError

    task_state: Any = None
    """All of a task's per-episode Python state (saved with the simulator state)."""

    # -------------------------------------------------------------- gymnasium API
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, Any], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        mujoco.mj_resetData(self.model, self.data)
        self.welds.restore(self._eq_data0)
        self.model.body_pos[:] = self._body_pos0
        self.commands = {side: ArmCommand() for side in ARM_NAMES}
        self._hold_reach = dict.fromkeys(ARM_NAMES, 0.0)
        self.step_count = 0
        self.stages_reached = []
        self._takeover_start = {}
        self._initialize_episode(options)
        mujoco.mj_forward(self.model, self.data)
        self._after_reset()
        schedules = options.get("perturbations")
        self._perturb = PerturbationRunner(
            resolve_schedules(schedules, self.hooks) if schedules is not None
            else self._default_perturbations,
            self.control_hz,
        )
        self._result = self._rubric()
        self._note_stage(self._result)
        self.prefix_trajectory = {"observations": [], "actions": []}
        obs = self._observation()
        if options.get("prefix") is not None:
            obs = self._run_expert_prefix(options, obs)
        return obs, self._info(self._result)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, Any], float, bool, bool, dict[str, Any]]:
        a = self._check_action(action)
        self._apply_action(a)
        mujoco.mj_step(self.model, self.data, nstep=self.n_substeps)
        # mj_step leaves poses from before its last substep: refresh them (and
        # the cameras) so an observation describes the state it comes with.
        mujoco.mj_kinematics(self.model, self.data)
        mujoco.mj_camlight(self.model, self.data)
        self._update_grasps()
        self._after_control_step()
        self.step_count += 1
        self._fire_perturbations()
        result = self._rubric()
        self._perturb.update(result.score, self.step_count)
        previous = self._result.score if self._result is not None else 0.0
        self._result = result
        self._note_stage(result)
        terminated = result.success or result.broken is not None
        truncated = (not terminated and self.max_episode_steps is not None
                     and self.step_count >= self.max_episode_steps)
        return (self._observation(), result.score - previous, terminated, truncated,
                self._info(result))

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        h, w = self.render_size
        return self.render_camera("top", h, w)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    # ------------------------------------------------------------ state helpers
    def get_state(self) -> dict[str, Any]:
        """A snapshot of the whole episode (simulator, attachments, task state)."""
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        size = mujoco.mj_stateSize(self.model, spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, spec)
        return {
            "physics": state,
            "eq_data": self.welds.state(),
            "body_pos": self.model.body_pos.copy(),
            "task": copy.deepcopy(self.task_state),
            "commands": copy.deepcopy(self.commands),
            "hold_reach": dict(self._hold_reach),
            "step_count": self.step_count,
            "stages_reached": list(self.stages_reached),
            "perturb": copy.deepcopy(self._perturb),
            "result": self._result,
            "np_random": copy.deepcopy(self.np_random.bit_generator.state),
        }

    def set_state(self, snapshot: dict[str, Any]) -> dict[str, Any]:
        """Restore :meth:`get_state`'s snapshot; returns the observation there."""
        self.welds.restore(snapshot["eq_data"])
        self.model.body_pos[:] = snapshot["body_pos"]
        mujoco.mj_setState(
            self.model, self.data, snapshot["physics"], mujoco.mjtState.mjSTATE_INTEGRATION
        )
        mujoco.mj_forward(self.model, self.data)
        self.task_state = copy.deepcopy(snapshot["task"])
        self.commands = copy.deepcopy(snapshot["commands"])
        self._hold_reach = dict(snapshot["hold_reach"])
        self.step_count = snapshot["step_count"]
        self.stages_reached = list(snapshot["stages_reached"])
        self._perturb = copy.deepcopy(snapshot["perturb"])
        self._result = snapshot["result"]
        self.np_random.bit_generator.state = copy.deepcopy(snapshot["np_random"])
        return self._observation()

    @property
    def result(self) -> RubricResult:
        assert self._result is not None, "reset() first"
        return self._result

    # ---------------------------------------------------- expert-prefix takeovers
    def begin_takeover(self) -> None:
        """Note the state a takeover starts from (the policy acts from now on):
        :meth:`wrong_branch` compares the episode's end with it."""
        self._takeover_start = self.takeover_snapshot()

    def takeover_snapshot(self) -> dict[str, Any]:
        """What a task's :meth:`wrong_branch` needs of the takeover's start."""
        return {}

    def wrong_branch(self, stage: str, start: dict[str, Any]) -> str | None:
        """How the episode shows the aliased decision of ``stage`` taken the
        other way (a task overrides this; ``None``: it does not), judged from
        the rubric and the final state against ``start``
        (:meth:`takeover_snapshot` at the takeover)."""
        return None

    def takeover_outcome(self, stage: str, completed: bool) -> str:
        """The takeover's outcome (:data:`ltbench.core.types.TAKEOVER_OUTCOMES`), at
        the episode's end, for a takeover at ``stage``."""
        if completed:
            return "completed"
        if self.wrong_branch(stage, self._takeover_start) is not None:
            return "wrong_branch"
        return "motor_failure" if self.result.broken is None else "broken_rule"

    def render_camera(self, camera: str, height: int, width: int) -> np.ndarray:
        """An RGB frame (new array) from one of the scene's cameras."""
        renderer = self._renderers.get((height, width))
        if renderer is None:
            renderer = mujoco.Renderer(self.model, height, width)
            self._renderers[(height, width)] = renderer
        renderer.update_scene(self.data, camera=CAMERA_NAMES.get(camera, camera))
        return renderer.render().copy()

    def mocap_pos(self, side: str) -> np.ndarray:
        return self.data.mocap_pos[self._ids.mocap[side]].copy()

    def mocap_quat(self, side: str) -> np.ndarray:
        return self.data.mocap_quat[self._ids.mocap[side]].copy()

    def palm_pos(self, side: str) -> np.ndarray:
        return self.data.xpos[self._ids.palm[side]].copy()

    def place_gripper(self, side: str, pos: Sequence[float], quat: Sequence[float] = (
            1, 0, 0, 0)) -> None:
        """Put a gripper and its mocap target at a pose (at reset). The default
        orientation (identity) points the fingers down."""
        m = self._ids.mocap[side]
        self.data.mocap_pos[m] = pos
        self.data.mocap_quat[m] = quat
        qadr = self._ids.free_qpos[side]
        self.data.qpos[qadr:qadr + 3] = pos
        self.data.qpos[qadr + 3:qadr + 7] = quat

    def holding(self, side: str) -> str | None:
        """The part a gripper holds, or ``None``."""
        return self._holdings()[side]

    def _holdings(self) -> dict[str, str | None]:
        """Per arm, the part it holds: a function of the welds' flags alone,
        worked out again only when a flag changed (the step asks for it
        many times)."""
        flags = self.views.eq_active.tobytes()
        if flags != self._holdings_of[0]:
            self._holdings_of = (flags, {
                side: next((part for part, eq in self._grasp_eq[side] if flags[eq]), None)
                for side in ARM_NAMES})
        return self._holdings_of[1]

    def opening(self, side: str) -> float:
        a, b = self._ids.finger_qpos[side]
        return float(self.data.qpos[a] + self.data.qpos[b])

    # -------------------------------------------------------------- internals
    def _check_action(self, action: np.ndarray) -> list[float]:
        """The action as 16 Python floats, clipped to [-1, 1]; a wrong shape
        or a NaN or inf raises ``ActionError``."""
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (ACTION_DIM,):
            raise ActionError(f"action must have shape ({ACTION_DIM},), got {a.shape}")
        flat = a.tolist()
        # a NaN or an inf makes the sum non-finite (so may a huge finite value:
        # the exact check decides)
        if not math.isfinite(sum(flat)) and not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a)).tolist()
            raise ActionError(f"action has non-finite values (NaN or inf) at indices {bad}")
        if -1.0 <= min(flat) and max(flat) <= 1.0:
            return flat
        return [-1.0 if x < -1.0 else 1.0 if x > 1.0 else x for x in flat]

    def _apply_action(self, a: list[float]) -> None:
        # Python floats throughout: for 16 numbers, numpy's per-call cost
        # would be most of the work. Each bound is applied as max, then min.
        dpos = MAX_SPEED / self.control_hz
        mocap_pos, ctrl = self.views.mocap_pos, self.views.ctrl
        x_low, y_low, z_floor = _WORK_LOW
        x_high, y_high, z_high = _WORK_HIGH
        for k, arm in enumerate(self._arms):
            dx, dy, dz, droll, dpitch, dyaw, grip, trigger = a[8 * k: 8 * k + 8]
            m = arm.mocap
            x = mocap_pos[m, 0] + dx * dpos
            y = mocap_pos[m, 1] + dy * dpos
            z = mocap_pos[m, 2] + dz * dpos
            z_low = z_floor + self._hold_reach[arm.side]
            x = x_low if x_low > x else x
            y = y_low if y_low > y else y
            z = z_low if z_low > z else z
            mocap_pos[m, 0] = x_high if x_high < x else x
            mocap_pos[m, 1] = y_high if y_high < y else y
            mocap_pos[m, 2] = z_high if z_high < z else z
            if droll or dpitch or dyaw:
                scale = MAX_ANG_SPEED / self.control_hz
                q0, q1, q2, q3 = quat_mul(
                    euler_delta_quat((droll * scale, dpitch * scale, dyaw * scale)),
                    arm.mocap_quat).tolist()
                norm = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)  # as q.dot(q) adds
                mocap_quat = self.views.mocap_quat
                mocap_quat[m, 0], mocap_quat[m, 1] = q0 / norm, q1 / norm
                mocap_quat[m, 2], mocap_quat[m, 3] = q2 / norm, q3 / norm
            command = self.commands[arm.side]
            command.grip, command.trigger = grip, trigger > 0
            target = (1.0 - grip) * (MAX_OPENING / 4.0)
            for act in arm.finger_act:
                ctrl[act] = target

    def _update_grasps(self) -> None:
        """Grasp on closing, release on opening.

        A part is grasped when the grip command closes (> 0.5), the part's
        centre is within ``GRASP_RADIUS`` of the grasp site and both fingers
        touch it: the fingers are closed around the part.
        """
        if not self.graspable:
            return
        for side in ARM_NAMES:
            held = self.holding(side)
            cmd = self.commands[side]
            if held is not None:
                if cmd.grip < 0:
                    self.welds.deactivate(grasp_weld(side, held))
                    self._hold_reach[side] = 0.0
                continue
            if cmd.grip <= 0.5:
                continue
            xpos, site = self.views.xpos, self._ids.grasp_site[side]
            sx, sy, sz = (self.views.site_xpos[site, 0], self.views.site_xpos[site, 1],
                          self.views.site_xpos[site, 2])
            radius = GRASP_RADIUS * self.tolerance_scale
            for part, body in self._parts:
                dx, dy, dz = xpos[body, 0] - sx, xpos[body, 1] - sy, xpos[body, 2] - sz
                near = math.sqrt(dx * dx + dy * dy + dz * dz)  # np.linalg.norm's number
                if (near <= radius
                        and self._grasp_allowed(side, part)
                        and self._fingers_touch(side, part)):
                    self.welds.activate(grasp_weld(side, part))
                    self._hold_reach[side] = self._reach_below_tips(side, part)
                    break

    def _fingers_touch(self, side: str, part: str) -> bool:
        """Whether both of a gripper's fingers are in contact with a part's body."""
        fingers = self._ids.finger_bodies[side]
        part_body = self._ids.part[part]
        touching = set()
        m, d = self.model, self.data
        for c in d.contact[: d.ncon]:
            b1, b2 = int(m.geom_bodyid[c.geom1]), int(m.geom_bodyid[c.geom2])
            if b1 == part_body and b2 in fingers:
                touching.add(b2)
            elif b2 == part_body and b1 in fingers:
                touching.add(b1)
        return len(touching) == 2

    def _reach_below_tips(self, side: str, part: str) -> float:
        """How far a grasped part reaches below the fingertips (bounding spheres)."""
        tips_z = self.data.xpos[self._ids.palm[side]][2] - TIP_BELOW_PALM
        body = self._ids.part[part]
        geoms = np.flatnonzero(self.model.geom_bodyid == body)
        if geoms.size == 0:
            return 0.0
        lowest = float(np.min(self.data.geom_xpos[geoms, 2] - self.model.geom_rbound[geoms]))
        return max(0.0, tips_z - lowest)

    def _grasp_allowed(self, side: str, part: str) -> bool:
        """Whether ``part`` may be grasped now (tasks forbid grasping installed parts)."""
        return all(self.holding(s) != part for s in ARM_NAMES)

    def _fire_perturbations(self) -> None:
        if not self._perturb.schedules:  # nothing can fire this episode
            return
        due = self._perturb.due(
            self.step_count, self.stages_reached, lambda: float(self.np_random.random())
        )
        for schedule in due:
            before = self._rubric()
            undid = bool(self.hooks[schedule.hook].apply(self))
            self._perturb.fired(schedule, self.step_count, before.stage_name, before.score, undid)
            if undid:
                after = self._rubric()
                self.stages_reached = [
                    s for s in self.stages_reached
                    if self.stage_names.index(s) <= after.stage
                ]
                for s in self.stage_names[after.stage + 1:]:
                    self._perturb.with_stage_forgotten(s)

    def _note_stage(self, result: RubricResult) -> None:
        for name in self.stage_names[1: result.stage + 1]:
            if name not in self.stages_reached:
                self.stages_reached.append(name)

    def _run_expert_prefix(self, options: dict[str, Any], obs: dict[str, Any]) -> dict[str, Any]:
        if options["prefix"] != "expert":
            raise ConfigError(f"options['prefix'] must be 'expert', got {options['prefix']!r}")
        until = options.get("until_stage")
        if isinstance(until, str):
            if until not in self.stage_names:
                raise UnknownNameError("stage", until, self.stage_names)
            until = self.stage_names.index(until)
        if not isinstance(until, int) or not 0 <= until < len(self.stage_names):
            raise ConfigError(
                f"options['until_stage'] must be a stage name or index in "
                f"[0, {len(self.stage_names) - 1}], got {options.get('until_stage')!r}"
            )
        limit = min(int(options.get("prefix_max_steps", 100_000)),
                    self.max_episode_steps or 100_000)
        while self.result.stage < until:
            if self.step_count >= limit or self.result.broken is not None:
                raise RuntimeError(
                    f"the expert did not reach stage {self.stage_names[until]!r} "
                    f"(stopped at {self.result.stage_name!r} after {self.step_count} steps)"
                )
            action = self.expert_action()
            self.prefix_trajectory["observations"].append(obs)
            self.prefix_trajectory["actions"].append(action)
            obs, *_ = self.step(action)
        return obs

    def _make_observation_space(self) -> spaces.Dict:
        n_arms, n_obj = len(ARM_NAMES), len(self.object_names)
        d: dict[str, spaces.Space[Any]] = {
            "proprio": spaces.Box(np.tile(PROPRIO_LOW, (n_arms, 1)),
                                  np.tile(PROPRIO_HIGH, (n_arms, 1)), dtype=np.float64),
            "instruction": InstructionSpace(self.instruction_max_length,
                                            charset=INSTRUCTION_CHARSET),
            "phase": spaces.Discrete(2),
        }
        if self.obs_mode in ("state", "state+rgb", "privileged"):
            d["objects"] = spaces.Box(np.tile(OBJECT_LOW, (n_obj, 1)),
                                      np.tile(OBJECT_HIGH, (n_obj, 1)), dtype=np.float64)
        if self.obs_mode == "privileged":
            d["hidden"] = spaces.Box(0.0, 1.0, (len(self.hidden_names),), np.float64)
            d["stage"] = spaces.Discrete(len(self.stage_names))
        if "rgb" in self.obs_mode:
            for cam in CAMERAS:
                d[f"rgb_{cam}"] = spaces.Box(
                    0, 255, (self.image_size, self.image_size, 3), np.uint8
                )
        return spaces.Dict(d)

    def _observation(self) -> dict[str, Any]:
        obs: dict[str, Any] = {
            "proprio": self._proprio(),
            "instruction": self.instruction,
            "phase": int(self._phase()),
        }
        if self._observes_objects:
            obs["objects"] = self._objects()
        if self.obs_mode == "privileged":
            obs["hidden"] = np.asarray(self._hidden(), dtype=np.float64).copy()
            obs["stage"] = int(self.result.stage)
        if "rgb" in self.obs_mode:
            for cam in CAMERAS:
                obs[f"rgb_{cam}"] = self.render_camera(cam, self.image_size, self.image_size)
        return obs

    # The observation is a few dozen numbers: it is read from MuJoCo in a few
    # batched reads and put together with Python floats, since numpy's
    # per-call cost would be most of the work.
    def _proprio(self) -> np.ndarray:
        """(arms, 9): palm position and quaternion, finger opening, holding flag.

        Palm positions stay inside the mocap workspace, so only the opening
        (soft finger limits) needs clipping to the space's bounds."""
        qpos = self.views.qpos
        rows: list[float] = []
        for arm in self._arms:
            a, b = arm.finger_qpos
            opening = qpos[a] + qpos[b]
            opening = _OPENING_LOW if _OPENING_LOW > opening else opening
            rows += arm.palm_pos.tolist()
            rows += arm.palm_quat.tolist()
            rows.append(_OPENING_HIGH if _OPENING_HIGH < opening else opening)
            rows.append(0.0 if self.holding(arm.side) is None else 1.0)
        return np.fromiter(rows, np.float64, len(rows)).reshape(len(self._arms), PROPRIO_DIM)

    def _objects(self) -> np.ndarray:
        """(n, 8): the observed pose of each object (positions clipped to
        ``POSITION_BOUND``) and a visible flag; an unseen object's row is zeros."""
        bodies = self._observed_bodies()
        seen = self.visibility.seen(self.data, bodies)
        high, low = POSITION_BOUND, -POSITION_BOUND
        rows: list[float] = []
        for (x, y, z, *quat), visible in zip(self._object_poses(bodies).tolist(), seen,
                                              strict=True):
            if visible:
                x = low if low > x else x
                y = low if low > y else y
                z = low if low > z else z
                rows += (high if high < x else x, high if high < y else y,
                         high if high < z else z, *quat, 1.0)
            else:
                rows += _UNSEEN_ROW
        return np.fromiter(rows, np.float64, len(rows)).reshape(-1, OBJECT_DIM)

    def _observed_bodies(self) -> np.ndarray:
        """The body of each ``objects`` row, (n,) ints (Gear Bot's rows
        follow roles; body 0 is an empty row)."""
        return self._object_bodies

    def _phase(self) -> int:
        return 0

    def _info(self, result: RubricResult) -> dict[str, Any]:
        info = result.info()
        info["stages"] = list(self.stages_reached)
        info["fired"] = [r.as_dict() for r in self._perturb.records]
        info["step"] = self.step_count
        return info


def grasp_weld(side: str, part: str) -> str:
    return f"grasp_{side}_{part}"


class _Arm:
    """One arm's ids and the views of its rows of ``MjData`` (row views stay
    valid as long as the data), read and written every step."""

    def __init__(self, side: str, ids: _Ids, data: mujoco.MjData) -> None:
        self.side = side
        self.mocap = ids.mocap[side]
        self.finger_act = ids.finger_act[side]
        self.finger_qpos = ids.finger_qpos[side]
        self.mocap_quat = data.mocap_quat[self.mocap]
        self.palm_pos = data.xpos[ids.palm[side]]
        self.palm_quat = data.xquat[ids.palm[side]]


class _Ids:
    """Integer ids of the named elements the framework touches every step."""

    def __init__(self, model: mujoco.MjModel, grippers: dict[str, GripperModel],
                 objects: Sequence[str], graspable: Sequence[str]) -> None:
        self.mocap = {s: int(model.body(g.mocap).mocapid[0]) for s, g in grippers.items()}
        self.palm = {s: model.body(g.palm).id for s, g in grippers.items()}
        self.grasp_site = {s: model.site(g.grasp_site).id for s, g in grippers.items()}
        self.free_qpos = {
            s: int(model.jnt_qposadr[model.joint(f"{s}/free/").id]) for s in grippers
        }
        self.finger_qpos = {
            s: tuple(int(model.jnt_qposadr[model.joint(j).id]) for j in g.finger_joints)
            for s, g in grippers.items()
        }
        self.finger_act = {
            s: tuple(model.actuator(a).id for a in g.finger_actuators) for s, g in grippers.items()
        }
        self.object = {name: model.body(name).id for name in objects}
        self.part = {name: model.body(name).id for name in graspable}
        self.finger_bodies = {
            s: {int(model.joint(j).bodyid[0]) for j in g.finger_joints} for s, g in grippers.items()
        }

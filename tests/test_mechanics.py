"""The framework's attachments: grasps, snap-fits, screws and the drill, welds.

Run on ``tests/mechanics_scene.py`` (one peg, one socket, one screw, one
drill). Each test starts from a state set directly (grippers and parts
placed, fingers opened) and then steps the env's ``step()`` with 16-d
actions, so the checks run on real physics.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
import pytest
from mechanics_scene import PEG_HALF, SNAP_WELD, MechanicsEnv

from ltbench.core.errors import UnknownNameError
from ltbench.envs.base import GRASP_RADIUS, grasp_weld
from ltbench.envs.mechanics import (
    SNAP_TOLERANCE,
    Drill,
    SnapFit,
    Tolerance,
    Welds,
    drill_engaged,
    pose_error,
    position_error,
    reduce_symmetry,
    reduce_symmetry_rows,
    site_distance,
)
from ltbench.envs.parts import set_free_pose, set_site_pose
from ltbench.envs.scene import PALM_HALF, axis_quat, quat_angle

SIDE = "right"
ARM = 8
"""Index of the right arm's first action entry."""
GRASP_BELOW_PALM = PALM_HALF[2] + 0.03
"""The grasp site's depth below the palm's centre (ltbench.envs.scene)."""
IDLE = np.zeros(16)


@pytest.fixture
def env() -> Iterator[MechanicsEnv]:
    e = MechanicsEnv(obs_mode="privileged")
    e.reset(seed=0)
    yield e
    e.close()


def action(*, dz: float = 0.0, grip: float = 0.0, trigger: float = 0.0) -> np.ndarray:
    """The right arm's action (the left one idle)."""
    a = np.zeros(16)
    a[ARM + 2], a[ARM + 6], a[ARM + 7] = dz, grip, trigger
    return a


def run(env: MechanicsEnv, a: np.ndarray, steps: int) -> dict:
    obs: dict = {}
    for _ in range(steps):
        obs, *_ = env.step(a)
    assert_stable(env)
    return obs


def assert_stable(env: MechanicsEnv) -> None:
    warnings = {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(env.data.warning)}
    assert not any(warnings.values()), warnings
    assert np.all(np.isfinite(env.data.qpos)) and np.all(np.isfinite(env.data.qvel))


def holding_flag(obs: dict) -> float:
    return float(obs["proprio"][1, 8])


def surround(env: MechanicsEnv, part: str, offset: tuple[float, float, float] = (0, 0, 0)
             ) -> None:
    """Open the right gripper around a part: its grasp site 2 mm above the
    part's centre, plus ``offset``."""
    centre = env.data.body(part).xpos
    env.place_gripper(SIDE, centre + np.array(offset) + [0, 0, GRASP_BELOW_PALM + 0.002])
    env.open_fingers(SIDE)


def grasp(env: MechanicsEnv, part: str) -> None:
    surround(env, part)
    run(env, action(grip=1.0), 5)
    assert env.holding(SIDE) == part


def teleport_drill_tip(env: MechanicsEnv, target: np.ndarray) -> None:
    """Move the right gripper and the drill it holds so the tip is at ``target``."""
    env.teleport_arm(SIDE, target - env.site_pos(env.drill.tip_site))


# ------------------------------------------------------------------- grasp
def test_closing_around_the_peg_grasps_lifts_and_releases_it(env: MechanicsEnv) -> None:
    z0 = float(env.data.body("peg").xpos[2])
    surround(env, "peg")
    obs = run(env, action(grip=1.0), 5)
    assert holding_flag(obs) == 1.0 and env.holding(SIDE) == "peg"
    assert env.welds.is_active(grasp_weld(SIDE, "peg"))
    run(env, action(dz=1.0, grip=1.0), 10)  # 5 mm a step
    assert float(env.data.body("peg").xpos[2]) == pytest.approx(z0 + 0.05, abs=0.005)
    obs = run(env, action(grip=-1.0), 1)
    assert holding_flag(obs) == 0.0 and env.holding(SIDE) is None
    run(env, action(grip=-1.0), 20)
    assert float(env.data.body("peg").xpos[2]) == pytest.approx(z0, abs=0.002)
    assert env.result.stage_name == "peg_inserted" and env.result.score == pytest.approx(1 / 3)


def test_closing_four_cm_away_does_not_grasp(env: MechanicsEnv) -> None:
    assert 0.04 > GRASP_RADIUS * env.tolerance_scale
    surround(env, "peg", offset=(0.0, 0.04, 0.0))
    obs = run(env, action(grip=1.0), 10)
    assert holding_flag(obs) == 0.0 and env.holding(SIDE) is None
    assert env.result.score == 0.0


def test_an_inserted_peg_cannot_be_grasped(env: MechanicsEnv) -> None:
    set_site_pose(env.model, env.data, env.peg.site, env.site_pos(env.socket.site))
    run(env, IDLE, 1)
    assert env.peg_inserted()
    surround(env, "peg")
    run(env, action(grip=1.0), 5)
    assert env.holding(SIDE) is None and env.peg_inserted()


# ---------------------------------------------------------------- snap-fit
def place_peg_at_socket(env: MechanicsEnv, dx: float = 0.0, yaw_deg: float = 0.0,
                        tilt_deg: float = 0.0) -> None:
    """Put the peg (free, at rest) with its site ``dx`` beside the socket
    site, turned by ``yaw_deg`` about z and tilted by ``tilt_deg`` about x."""
    quat = np.empty(4)
    mujoco.mju_euler2Quat(quat, np.radians([tilt_deg, 0.0, yaw_deg]), "xyz")
    lift = PEG_HALF[1] * np.sin(np.radians(abs(tilt_deg)))  # keep a tilted peg off the plate
    set_site_pose(env.model, env.data, env.peg.site,
                  env.site_pos(env.socket.site) + np.array([dx, 0.0, lift]), quat)
    mujoco.mj_forward(env.model, env.data)


@pytest.mark.parametrize(
    ("dx_factor", "yaw_factor", "tilt_factor", "snaps"),
    [
        (0.5, 0.0, 0.0, True),
        (0.0, 0.5, 0.0, True),
        (0.0, 0.0, 0.5, True),
        (1.5, 0.0, 0.0, False),
        (0.0, 1.5, 0.0, False),
        (0.0, 0.0, 1.5, False),
    ],
    ids=["pos-0.5x", "yaw-0.5x", "tilt-0.5x", "pos-1.5x", "yaw-1.5x", "tilt-1.5x"],
)
def test_snap_fit_obeys_its_tolerance(env: MechanicsEnv, dx_factor: float, yaw_factor: float,
                                      tilt_factor: float, snaps: bool) -> None:
    tol = SNAP_TOLERANCE
    place_peg_at_socket(env, dx=dx_factor * tol.pos, yaw_deg=yaw_factor * tol.angle_deg,
                        tilt_deg=tilt_factor * tol.angle_deg)
    run(env, IDLE, 1)
    assert env.peg_inserted() is snaps
    assert env.welds.is_active(SNAP_WELD) is snaps
    assert env.result.score == 0.0  # never grasped: the skipped milestone caps the score


def test_snapped_peg_is_seated_and_stays_put_when_pushed(env: MechanicsEnv) -> None:
    place_peg_at_socket(env, dx=0.5 * SNAP_TOLERANCE.pos, yaw_deg=4.0)
    run(env, IDLE, 5)
    assert env.peg_inserted()
    pos_err, angle_err = env.snap.error(env)
    assert pos_err < 0.0005 and np.degrees(angle_err) < 0.5  # pulled into its seat
    before = env.site_pos(env.peg.site)
    peg = env.model.body("peg").id
    env.data.xfrc_applied[peg, :3] = (0.8, 0.4, 1.0)  # sideways and up, twice its weight
    run(env, IDLE, 15)
    assert np.linalg.norm(env.site_pos(env.peg.site) - before) < 0.001
    env.snap.release(env)
    run(env, IDLE, 3)
    assert np.linalg.norm(env.site_pos(env.peg.site) - before) > 0.01  # free again: pushed off
    env.data.xfrc_applied[peg] = 0.0


def test_symmetric_peg_snaps_a_quarter_turn_round(env: MechanicsEnv) -> None:
    place_peg_at_socket(env, yaw_deg=90.0)
    assert env.snap.error(env)[1] == pytest.approx(0.0, abs=1e-6)
    run(env, IDLE, 5)
    assert env.peg_inserted()
    quat = env.data.body("peg").xquat
    turned = np.empty(4)
    mujoco.mju_euler2Quat(turned, np.radians([0.0, 0.0, 90.0]), "xyz")
    assert np.degrees(quat_angle(quat, turned)) < 0.5  # seated where it was, not turned back
    # the observation does not tell the quarter turns apart
    obs = env.step(IDLE)[0]
    assert np.allclose(obs["objects"][0, 3:7], [1, 0, 0, 0], atol=1e-3)


def test_asymmetric_snap_fit_rejects_a_quarter_turn(env: MechanicsEnv) -> None:
    place_peg_at_socket(env, yaw_deg=90.0)
    one_fold = SnapFit(env.peg.site, env.socket.site, SNAP_WELD, symmetry=1)
    assert np.degrees(one_fold.error(env)[1]) == pytest.approx(90.0)
    assert not one_fold.update(env) and not env.peg_inserted()


def test_snap_fit_waits_for_the_gripper_to_let_go(env: MechanicsEnv) -> None:
    grasp(env, "peg")
    run(env, action(dz=1.0, grip=1.0), 4)
    above = env.site_pos(env.socket.site) + np.array([0.0, 0.0, 0.01])  # outside the tolerance
    env.teleport_arm(SIDE, above - env.site_pos(env.peg.site))
    run(env, action(grip=1.0), 2)
    assert not env.snap.within_tolerance(env)
    run(env, action(dz=-1.0, grip=1.0), 2)  # down 1 cm, into the tolerance
    run(env, action(grip=1.0), 3)
    assert env.snap.within_tolerance(env) and env.holding(SIDE) == "peg"
    assert not env.peg_inserted()
    run(env, action(grip=-1.0), 1)
    assert env.peg_inserted() and env.holding(SIDE) is None
    assert env.result.stage_name == "screw_tightened"
    assert env.result.score == pytest.approx(2 / 3)


def test_grasping_an_installed_part_pulls_it_out(env: MechanicsEnv) -> None:
    """The scene forbids it; a task that allows it gets the snap released."""
    place_peg_at_socket(env)
    run(env, IDLE, 2)
    assert env.peg_inserted()
    surround(env, "peg")
    env.welds.activate(grasp_weld(SIDE, "peg"))  # as a permissive _grasp_allowed would
    assert not env.snap.update(env)
    assert not env.peg_inserted() and env.holding(SIDE) == "peg"
    run(env, action(dz=1.0, grip=1.0), 6)
    assert env.data.body("peg").xpos[2] > env.site_pos(env.socket.site)[2] + 0.05


def test_snap_weld_declared_part_first_seats_the_same(env: MechanicsEnv) -> None:
    i = env.welds.id(SNAP_WELD)
    m = env.model
    m.eq_obj1id[i], m.eq_obj2id[i] = m.eq_obj2id[i], m.eq_obj1id[i]  # body1 = peg
    place_peg_at_socket(env, dx=0.003, yaw_deg=87.0)
    run(env, IDLE, 10)
    assert env.peg_inserted()
    pos_err, angle_err = env.snap.error(env)
    assert pos_err < 0.0005 and np.degrees(angle_err) < 0.5


def test_tolerance_scale_widens_the_snap(env: MechanicsEnv) -> None:
    wide = MechanicsEnv(tolerance_scale=2.0)
    wide.reset(seed=0)
    place_peg_at_socket(wide, dx=1.5 * SNAP_TOLERANCE.pos)
    run(wide, IDLE, 1)
    assert wide.peg_inserted()
    wide.close()


# ------------------------------------------------------------ screw + drill
@pytest.fixture
def drill_on_screw(env: MechanicsEnv) -> MechanicsEnv:
    """The right gripper holds the drill (picked from its dock, lifted out),
    its tip resting on the screw head."""
    grasp(env, "drill")
    run(env, action(dz=1.0, grip=1.0), 14)  # 7 cm: the bit clears the dock
    teleport_drill_tip(env, env.site_pos(env.screw.head_site) + np.array([0, 0, 0.001]))
    run(env, action(grip=1.0), 3)
    assert env.holding(SIDE) == "drill"
    return env


def test_held_drill_with_trigger_tightens_the_screw_to_one(drill_on_screw: MechanicsEnv
                                                            ) -> None:
    env = drill_on_screw
    assert env.screw_tightness() == 0.0
    tightness = []
    for _ in range(45):  # 1.5 s; two turns at 2 turns/s take 1 s
        obs = run(env, action(grip=1.0, trigger=1.0), 1)
        tightness.append(env.screw_tightness())
        assert obs["hidden"][0] == pytest.approx(tightness[-1])
    assert np.all(np.diff(tightness) >= -1e-9) and tightness[3] > 0.0
    assert tightness[-1] == 1.0 and tightness.index(1.0) < 40
    angle = float(env.data.joint(env.screw.joint).qpos[0])
    run(env, action(grip=1.0, trigger=1.0), 15)  # it stops there
    assert float(env.data.joint(env.screw.joint).qpos[0]) == pytest.approx(angle, abs=1e-3)
    assert env.data.actuator(env.screw.actuator).ctrl[0] == 0.0
    assert env.screw.is_tight(env.model, env.data)


def test_drill_without_trigger_does_not_turn(drill_on_screw: MechanicsEnv) -> None:
    run(drill_on_screw, action(grip=1.0, trigger=0.0), 20)
    assert drill_on_screw.screw_tightness() == 0.0


def test_drill_two_cm_away_does_not_turn(drill_on_screw: MechanicsEnv) -> None:
    env = drill_on_screw
    teleport_drill_tip(env, env.site_pos(env.screw.head_site) + np.array([0.02, 0.0, 0.001]))
    run(env, action(grip=1.0, trigger=1.0), 20)
    assert env.screw_tightness() == 0.0
    assert env.drill.tip_distance(env, env.screw) > 0.015


def test_released_drill_stops_turning(drill_on_screw: MechanicsEnv) -> None:
    env = drill_on_screw
    run(env, action(grip=1.0, trigger=1.0), 6)
    assert 0.0 < env.screw_tightness() < 0.5
    # let go, trigger still pressed: the grasp ends after the step that opens
    # the fingers, the screw then brakes within a step
    run(env, action(grip=-1.0, trigger=1.0), 2)
    assert env.holding(SIDE) is None
    turned = env.screw_tightness()
    run(env, action(grip=-1.0, trigger=1.0), 15)
    assert env.screw_tightness() == pytest.approx(turned, abs=1e-3)


def test_free_drill_on_the_screw_does_not_turn_it(env: MechanicsEnv) -> None:
    on_head = env.site_pos(env.screw.head_site) + np.array([0, 0, 0.001])
    set_site_pose(env.model, env.data, env.drill.tip_site, on_head, (0, 1, 0, 0))  # bit down
    mujoco.mj_forward(env.model, env.data)
    assert not env.drill.engaged(env, env.screw)
    run(env, action(grip=0.0, trigger=1.0), 10)
    assert env.screw_tightness() < 1e-6  # the drill's weight may nudge the hinge, not turn it


def test_drill_tilted_off_the_screw_axis_does_not_turn(drill_on_screw: MechanicsEnv) -> None:
    env = drill_on_screw
    a = action(grip=1.0)
    a[ARM + 3] = 1.0  # roll at 1.5 rad/s
    run(env, a, 10)  # 0.5 rad, 29 degrees
    teleport_drill_tip(env, env.site_pos(env.screw.head_site) + np.array([0, 0, 0.001]))
    run(env, action(grip=1.0, trigger=1.0), 20)
    assert env.screw_tightness() == 0.0
    m, d = env.model, env.data
    tip, head = m.site(env.drill.tip_site).id, m.site(env.screw.head_site).id
    assert drill_engaged(d, tip, head, held=True, trigger=True, tolerance=0.006)
    assert not drill_engaged(d, tip, head, held=True, trigger=True, tolerance=0.006,
                             max_angle_deg=20.0)
    lenient = Drill(env.drill.body, env.drill.tip_site, Tolerance(0.006, 40.0))
    assert lenient.engaged(env, env.screw)


def test_drill_engaged_needs_hold_and_trigger(drill_on_screw: MechanicsEnv) -> None:
    m, d = drill_on_screw.model, drill_on_screw.data
    tip, head = m.site(drill_on_screw.drill.tip_site).id, m.site("screw_head").id
    assert drill_engaged(d, tip, head, held=True, trigger=True, tolerance=0.006,
                         max_angle_deg=20.0)
    assert not drill_engaged(d, tip, head, held=False, trigger=True, tolerance=0.006)
    assert not drill_engaged(d, tip, head, held=True, trigger=False, tolerance=0.006)


def test_tightness_is_hidden_and_settable(env: MechanicsEnv) -> None:
    snapshot = env.get_state()
    obs0 = env.step(IDLE)[0]
    env.set_state(snapshot)
    env.screw.set_tightness(env.model, env.data, 1.0)
    mujoco.mj_forward(env.model, env.data)
    obs1 = env.step(IDLE)[0]
    assert obs1["hidden"][0] == 1.0 and obs0["hidden"][0] == 0.0
    np.testing.assert_allclose(obs0["objects"], obs1["objects"], atol=1e-6)
    with pytest.raises(ValueError, match="tightness"):
        env.screw.set_tightness(env.model, env.data, 1.5)


# ------------------------------------------------------------------- welds
def test_activating_a_weld_holds_the_current_pose(env: MechanicsEnv) -> None:
    """A peg in the air at an odd angle, welded to the palm, does not jump."""
    env.open_fingers(SIDE)
    palm = env.palm_pos(SIDE)
    quat = np.empty(4)
    mujoco.mju_euler2Quat(quat, np.radians([25.0, -10.0, 40.0]), "xyz")
    set_free_pose(env.model, env.data, "peg", palm + np.array([0.01, 0.005, -0.11]), quat)  # below
    # the fingertips, touching nothing
    mujoco.mj_forward(env.model, env.data)
    peg0, palm0 = env.data.body("peg").xpos.copy(), palm
    peg_q0 = env.data.body("peg").xquat.copy()
    env.welds.activate(grasp_weld(SIDE, "peg"))
    run(env, action(grip=0.0), 10)
    assert env.holding(SIDE) == "peg"
    assert np.linalg.norm(env.data.body("peg").xpos - peg0) < 0.001
    assert np.linalg.norm(env.palm_pos(SIDE) - palm0) < 0.001
    assert np.degrees(quat_angle(env.data.body("peg").xquat, peg_q0)) < 0.5


def test_state_round_trip_restores_welds(env: MechanicsEnv) -> None:
    place_peg_at_socket(env, dx=0.002, yaw_deg=3.0)
    run(env, IDLE, 10)  # seated
    assert env.welds.is_active(SNAP_WELD)
    relpose = env.welds.relpose(SNAP_WELD)
    snapshot = env.get_state()
    env.welds.deactivate(SNAP_WELD)
    env.welds.activate_at(SNAP_WELD, (0.1, 0.2, 0.3), (0.0, 0.0, 0.0, 1.0))
    env.welds.deactivate(SNAP_WELD)
    obs = env.set_state(snapshot)
    assert env.welds.is_active(SNAP_WELD) and env.peg_inserted()
    for restored, saved in zip(env.welds.relpose(SNAP_WELD), relpose, strict=True):
        np.testing.assert_array_equal(restored, saved)
    assert obs["hidden"][0] == 0.0
    before = env.site_pos(env.peg.site)
    run(env, IDLE, 5)
    assert np.linalg.norm(env.site_pos(env.peg.site) - before) < 0.0005


def test_reset_clears_attachments(drill_on_screw: MechanicsEnv) -> None:
    env = drill_on_screw
    run(env, action(grip=1.0, trigger=1.0), 10)
    assert env.screw_tightness() > 0.0
    obs, _ = env.reset(seed=1)
    assert env.holding(SIDE) is None and not env.peg_inserted()
    assert obs["hidden"][0] == 0.0 and obs["proprio"][1, 8] == 0.0
    assert not any(env.data.eq_active[env.welds.id(grasp_weld(s, p))]
                   for s in ("left", "right") for p in env.graspable)


def test_unknown_weld_name_lists_the_valid_ones(env: MechanicsEnv) -> None:
    with pytest.raises(UnknownNameError, match="peg_in_socket"):
        env.welds.activate("peg_in_sockett")
    assert isinstance(env.welds, Welds)


# --------------------------------------------------------------- milestones
def test_milestones_in_order_reach_full_score(drill_on_screw: MechanicsEnv) -> None:
    """From states: the peg grasped (the drill already held), the peg placed
    in its socket, the screw driven tight."""
    env = drill_on_screw
    assert env.result.score == 0.0
    env.task_state.peg_grasped = True  # as if the left hand had held it
    set_site_pose(env.model, env.data, env.peg.site, env.site_pos(env.socket.site))
    mujoco.mj_forward(env.model, env.data)
    _, reward, *_ = env.step(action(grip=1.0))
    assert env.result.score == pytest.approx(2 / 3) and reward == pytest.approx(2 / 3)
    rewards: list[float] = []
    terminated, info = False, dict[str, Any]()
    for _ in range(45):
        _, reward, terminated, _, info = env.step(action(grip=1.0, trigger=1.0))
        rewards.append(reward)
        if terminated:
            break
    assert terminated and info["success"] and info["score"] == pytest.approx(1.0)
    assert sum(rewards) == pytest.approx(1 / 3)
    assert sum(v for k, v in info.items() if k.startswith("rubric/")) == pytest.approx(1.0)
    assert_stable(env)


def test_tightened_screw_alone_does_not_score(env: MechanicsEnv) -> None:
    env.screw.set_tightness(env.model, env.data, 1.0)
    mujoco.mj_forward(env.model, env.data)
    _, _, _, _, info = env.step(IDLE)
    assert info["score"] == 0.0  # a skipped milestone caps the score


# ------------------------------------------------------------ helpers, soak
def test_pose_error_and_symmetry_reduction() -> None:
    q = np.empty(4)
    mujoco.mju_euler2Quat(q, np.radians([0.0, 0.0, 97.0]), "xyz")
    reduced = reduce_symmetry(q, 4)
    assert np.degrees(quat_angle(reduced, np.array([1.0, 0, 0, 0]))) == pytest.approx(7.0)
    assert reduced[0] >= 0
    np.testing.assert_allclose(reduce_symmetry(q, 1), q)
    assert Tolerance(0.005, 10.0).scaled(2.0) == Tolerance(0.01, 20.0)
    assert Tolerance(0.005, 10.0).holds(0.004, np.radians(9.0))
    assert not Tolerance(0.005, 10.0).holds(0.004, np.radians(11.0))
    assert callable(pose_error)


def test_symmetry_rows_give_reduce_symmetrys_numbers() -> None:
    """Bit for bit, row by row: random orientations, yaw-only ones (exact
    zeros in x and y), exact ties between two turns (45 degrees for a square),
    a negative w, and the identity."""
    rng = np.random.default_rng(0)
    q = rng.normal(size=(100, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    yaws = [axis_quat((0, 0, 1), a) for a in (0.3, -0.3, np.pi / 4, -np.pi / 4, np.pi / 2,
                                                 np.pi, 3.0, 0.0)]
    rows = np.vstack([q, yaws, [[-1.0, 0, 0, 0], [0, 0, 0, 1.0], [-0.5, 0.5, -0.5, 0.5]]])
    for symmetry in (1, 2, 4, 36):
        expected = np.array([reduce_symmetry(row, symmetry) for row in rows])
        assert reduce_symmetry_rows(rows, symmetry).tobytes() == expected.tobytes(), symmetry


def test_site_distance_is_the_position_error(env: MechanicsEnv) -> None:
    run(env, action(dz=-0.3), 20)
    sites = range(env.model.nsite)
    for a in sites:
        for b in sites:
            assert site_distance(env.views, a, b) == position_error(env.data, a, b)


def test_holding_follows_a_weld_switched_directly(env: MechanicsEnv) -> None:
    """``holding`` reads the welds' flags each time, however they were set."""
    peg = env.peg.body
    assert env.holding(SIDE) is None
    env.welds.activate(grasp_weld(SIDE, peg))
    assert env.holding(SIDE) == peg and env.holding("left") is None
    snapshot = env.get_state()
    env.data.eq_active[env.welds.id(grasp_weld(SIDE, peg))] = 0
    assert env.holding(SIDE) is None
    env.set_state(snapshot)
    assert env.holding(SIDE) == peg
    env.reset(seed=0)
    assert env.holding(SIDE) is None


def test_random_actions_stay_stable() -> None:
    env = MechanicsEnv()
    env.reset(seed=3)
    rng = np.random.default_rng(3)
    for _ in range(300):
        env.step(rng.uniform(-1, 1, 16))
    assert_stable(env)
    env.close()

"""Grasps, snap-fits and screws: attachments switched at runtime.

Every attachment is a weld equality constraint declared (inactive) in the
MJCF with :func:`add_weld` and switched on through ``data.eq_active`` only
when an explicit tolerance check passes. Its relative pose (in
``model.eq_data``) is set at that moment: a grasp holds the pose the bodies
have (nothing jumps); a snap-fit pulls the part into its exact seat.
:class:`Welds` keeps the relative poses with the episode's state, so saving
and restoring a simulator state restores the attachments too
(``eq_active`` is part of ``mjSTATE_INTEGRATION``; ``eq_data`` is saved
beside it).

- **Grasp** (run by ``ltbench.envs.base.LtbenchEnv``): a part is welded to the palm
  when the grip command closes the fingers with the part's centre near the
  grasp site, and released when the grip opens.
- **Snap-fit** (:class:`SnapFit`): a part's insertion site snaps to a socket
  site once it is within the position and angle tolerance (angles modulo the
  part's rotational symmetry) *and no gripper holds the part*: the part
  snaps when it is let go in place, so a grasp weld and a snap weld never
  pull on the same part at once. A task that lets a gripper grasp an
  installed part pulls it out: the snap releases.
- **Screw** (:class:`Screw`, :class:`Drill`, :func:`drive_screws`): a hinge
  joint turned by a velocity actuator, only while a held drill's trigger is
  pressed and its tip is on the screw head (within position tolerance, the
  bit roughly along the screw's axis). Its tightness, the hinge angle over
  ``turns_to_tighten`` turns clipped to [0, 1], is hidden state: it rises to
  1 and stops there.

Tolerances are given at ``tolerance_scale`` 1 and multiplied by the env's
``tolerance_scale`` when checked.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import NamedTuple, Protocol, TypeVar

import mujoco
import numpy as np
import numpy.typing as npt
from dm_control import mjcf

from ltbench.core.errors import UnknownNameError
from ltbench.core.types import ARM_NAMES
from ltbench.envs.scene import quat_angle
from ltbench.envs.views import DataViews, Numbers, numbers

_T = TypeVar("_T")
_K = TypeVar("_K")
_REL_POS = slice(3, 6)
_REL_QUAT = slice(6, 10)
_Z = np.array([0.0, 0.0, 1.0])
_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])
_PRUNE_FROM = 8
"""From this many symmetric turns on, :func:`_best_turn` prunes them first."""
_DEGREES = 180.0 / math.pi
"""Degrees per radian, the factor ``np.degrees`` multiplies by."""
ATTACH_SOLREF = (0.01, 1.0)
"""Time constant and damping ratio of the attachment welds."""


def add_weld(root: mjcf.RootElement, name: str, body1: str, body2: str, *,
             solref: tuple[float, float] = ATTACH_SOLREF) -> None:
    """Declare an inactive weld between two bodies (found by name in ``root``;
    an attached model's bodies as ``"left/palm"``)."""
    b1, b2 = root.find("body", body1), root.find("body", body2)
    if b1 is None or b2 is None:
        raise ValueError(f"weld {name!r}: no body {body1!r} or {body2!r}")
    root.equality.add("weld", name=name, body1=b1, body2=b2, active=False, solref=solref)


class Welds:
    """Runtime control of the model's attachment welds, by name.

    A weld's relative pose is the pose of its body2 in body1's frame; with
    the anchor at body2's origin (the default), the weld holds body2's
    origin at that position and its orientation at that rotation.
    """

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        self.model, self.data = model, data
        self.ids = {model.equality(i).name: i for i in range(model.neq)}
        self._active = numbers(data.eq_active)

    def id(self, name: str) -> int:
        """The equality id of a weld; an unknown name lists the valid ones."""
        i = self.ids.get(name)
        if i is None:
            raise UnknownNameError("weld", name, self.ids)
        return i

    def bodies(self, name: str) -> tuple[int, int]:
        """The ids of the weld's body1 and body2."""
        i = self.id(name)
        return int(self.model.eq_obj1id[i]), int(self.model.eq_obj2id[i])

    def is_active(self, name: str) -> bool:
        return bool(self._active[self.id(name)])

    def activate(self, name: str) -> None:
        """Switch a weld on, holding the bodies at their current relative pose.

        Reads ``xpos``/``xquat``, so the data must be current (as after
        ``mj_step`` or ``mj_forward``).
        """
        b1, b2 = self.bodies(name)
        q1_inv = np.empty(4)
        mujoco.mju_negQuat(q1_inv, self.data.xquat[b1])
        rel = np.empty(3)
        mujoco.mju_rotVecQuat(rel, self.data.xpos[b2] - self.data.xpos[b1], q1_inv)
        rel_q = np.empty(4)
        mujoco.mju_mulQuat(rel_q, q1_inv, self.data.xquat[b2])
        self.activate_at(name, rel, rel_q)

    def activate_at(self, name: str, pos: npt.ArrayLike, quat: npt.ArrayLike) -> None:
        """Switch a weld on with a given pose of body2 in body1's frame; the
        constraint then pulls the bodies there (softly, at ``solref``)."""
        i = self.id(name)
        q = np.asarray(quat, dtype=float)
        self.model.eq_data[i, _REL_POS] = pos
        self.model.eq_data[i, _REL_QUAT] = q / np.linalg.norm(q)
        self.data.eq_active[i] = 1

    def relpose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """The weld's relative pose (position, quaternion) of body2 in body1's frame."""
        i = self.id(name)
        return self.model.eq_data[i, _REL_POS].copy(), self.model.eq_data[i, _REL_QUAT].copy()

    def deactivate(self, name: str) -> None:
        self._active[self.id(name)] = False

    def state(self) -> np.ndarray:
        """The relative poses of all welds (``eq_data``), a copy."""
        return self.model.eq_data.copy()

    def restore(self, eq_data: np.ndarray) -> None:
        self.model.eq_data[:] = eq_data


@dataclass(frozen=True)
class Tolerance:
    """Position (metres) and angle (degrees) tolerances of an attachment check."""

    pos: float
    angle_deg: float

    def scaled(self, scale: float) -> Tolerance:
        return _scaled(self, scale)

    def holds(self, pos_err: float, angle_err_rad: float) -> bool:
        return pos_err <= self.pos and angle_err_rad * _DEGREES <= self.angle_deg


@functools.cache
def _scaled(tolerance: Tolerance, scale: float) -> Tolerance:
    """:meth:`Tolerance.scaled`, made once per tolerance and scale (both few)."""
    return Tolerance(tolerance.pos * scale, tolerance.angle_deg * scale)


SNAP_TOLERANCE = Tolerance(pos=0.005, angle_deg=10.0)
"""Insertions at ``tolerance_scale`` 1: 5 mm and 10 degrees (DESIGN 3.3)."""
DRILL_TOLERANCE = Tolerance(pos=0.006, angle_deg=20.0)
"""A drill's tip on a screw head: tip within 6 mm of the head's centre, the
bit within 20 degrees of the screw's axis."""


def _site_quat(data: mujoco.MjData, site: int) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, data.site_xmat[site])
    return q


@functools.cache
def _z_turns(symmetry: int) -> np.ndarray:
    """(symmetry, 4) read-only quaternions of the turns by k/symmetry of a full
    turn about z, k = 0 .. symmetry - 1."""
    turns = np.empty((symmetry, 4))
    for k in range(symmetry):
        mujoco.mju_axisAngle2Quat(turns[k], _Z, 2 * np.pi * k / symmetry)
    turns.setflags(write=False)
    return turns


def _z_turn(k: int, symmetry: int) -> np.ndarray:
    return _z_turns(symmetry)[k]


_PRUNE_MARGIN = 1e-9
"""Turns whose ``|qa . qb_k|``, estimated in one batch, falls this far below
the largest estimate cannot give the smallest angle: the estimate is off by
rounding (~1e-16), and the angle falls at least as fast as the cosine rises."""


def _candidate_turns(qa: np.ndarray, qb: np.ndarray, turns: np.ndarray) -> list[int]:
    """The k that can give :func:`_best_turn`'s smallest angle, in order
    (every k if the estimate is not finite)."""
    a0, a1, a2, a3 = qb.tolist()
    left = np.array([[a0, -a1, -a2, -a3], [a1, a0, -a3, a2],  # qb * t == left @ t
                     [a2, a3, a0, -a1], [a3, -a2, a1, a0]])
    cos = np.abs(turns @ (left.T @ qa))  # (symmetry,) |qa . (qb * turn_k)|
    near = np.flatnonzero(cos >= cos.max() - _PRUNE_MARGIN).tolist()
    return near or list(range(len(turns)))


def _best_turn(qa: np.ndarray, qb: np.ndarray, symmetry: int) -> tuple[float, int]:
    """The smallest angle between ``qa`` and ``qb`` turned by k/symmetry of a
    full turn about its own z axis, and that k (the first, on a tie).

    With many turns (a tire's 36) only the candidates that a batched
    estimate leaves are evaluated exactly; the result is the same."""
    n = max(1, symmetry)
    turns = _z_turns(n)
    ks = range(n) if n < _PRUNE_FROM else _candidate_turns(qa, qb, turns)
    return _search_turns(qa, qb, turns, ks)


def _search_turns(qa: np.ndarray, qb: np.ndarray, turns: np.ndarray,
                  ks: Iterable[int]) -> tuple[float, int]:
    """:func:`_best_turn` over the turns ``ks`` (in increasing order)."""
    best, best_k = np.pi, 0
    qbk = np.empty(4)
    for k in ks:
        mujoco.mju_mulQuat(qbk, qb, turns[k])
        angle = quat_angle(qa, qbk)
        if angle < best:
            best, best_k = angle, k
    return best, best_k


def position_error(data: mujoco.MjData, site_a: int, site_b: int) -> float:
    """Distance between two sites, in metres."""
    return float(np.linalg.norm(data.site_xpos[site_a] - data.site_xpos[site_b]))


def site_distance(views: DataViews, site_a: int, site_b: int) -> float:
    """:func:`position_error` read through ``views`` (the same number)."""
    xpos = views.site_xpos
    dx = xpos[site_a, 0] - xpos[site_b, 0]
    dy = xpos[site_a, 1] - xpos[site_b, 1]
    dz = xpos[site_a, 2] - xpos[site_b, 2]
    return math.sqrt(dx * dx + dy * dy + dz * dz)


def _resolved(mechanism: object, where: _K, resolve: Callable[[_K], _T]) -> _T:
    """``resolve(where)`` (a mechanism's ids in a model, or views of a data),
    computed on the first call for that model or data and kept on the
    mechanism: task logic names its elements, the step reads them by id."""
    kept = mechanism.__dict__.get("_ids")
    if kept is None or kept[0] is not where:
        kept = (where, resolve(where))
        object.__setattr__(mechanism, "_ids", kept)  # frozen dataclasses too
    return kept[1]


def pose_error(data: mujoco.MjData, site_a: int, site_b: int, symmetry: int = 1) -> tuple[
    float, float
]:
    """Position and angle error between two sites; the angle is taken modulo a
    ``symmetry``-fold rotation about site b's z axis."""
    pos_err = position_error(data, site_a, site_b)
    angle, _ = _best_turn(_site_quat(data, site_a), _site_quat(data, site_b), symmetry)
    return pos_err, angle


def reduce_symmetry(quat: npt.ArrayLike, symmetry: int) -> np.ndarray:
    """An orientation modulo a ``symmetry``-fold turn about the body's own z
    axis: of the equivalent quaternions, the one nearest the identity, with
    ``w >= 0``. Symmetric bodies report this, so their observation does not
    reveal which of the equivalent poses they are in."""
    q = np.asarray(quat, dtype=float)
    _, k = _best_turn(_IDENTITY, q, symmetry)
    return _turned(q, k, max(1, symmetry))


def reduce_symmetry_rows(quats: npt.ArrayLike, symmetry: int) -> np.ndarray:
    """:func:`reduce_symmetry` of each row of ``quats`` (n, 4): the same
    numbers, with the candidate turns of all rows estimated in one batch
    (an observation reduces every symmetric part each step)."""
    q = np.array(quats, dtype=float)
    n = max(1, symmetry)
    turns = _z_turns(n)
    # |identity . (q * turn)| is |w| of the product: |q_w t_w - q_z t_z| (a turn about z)
    cos = np.abs(q[:, :1] * turns[:, 0] - q[:, 3:] * turns[:, 3])  # (rows, n)
    near = cos >= cos.max(axis=1, keepdims=True) - _PRUNE_MARGIN
    # A lone candidate is the answer: its cosine is above the margin, so its
    # angle is below pi and the exact search over it alone would return it.
    lone = (near.sum(axis=1) == 1).tolist()
    first = cos.argmax(axis=1).tolist()
    out: list[float] = []
    for i, row in enumerate(q.tolist()):
        if lone[i]:
            k = first[i]
        else:  # a near tie, or not finite (then every k)
            ks = np.flatnonzero(near[i]).tolist() or range(n)
            _, k = _search_turns(_IDENTITY, q[i], turns, ks)
        if k == 0 and all(row) and math.isfinite(sum(row)):
            # The product with the identity turn gives back each nonzero,
            # finite component exactly, however mju_mulQuat rounds.
            out += row if row[0] >= 0 else [-c for c in row]
        else:
            out += _turned(q[i], k, n).tolist()
    return np.fromiter(out, np.float64, len(out)).reshape(q.shape)


def _turned(q: np.ndarray, k: int, symmetry: int) -> np.ndarray:
    out = np.empty(4)
    mujoco.mju_mulQuat(out, q, _z_turns(symmetry)[k])
    return out if out[0] >= 0 else -out


class _Command(Protocol):
    @property
    def trigger(self) -> bool: ...


class AttachmentEnv(Protocol):
    """What the attachment checks read of an environment (``LtbenchEnv`` has it)."""

    @property
    def model(self) -> mujoco.MjModel: ...
    @property
    def data(self) -> mujoco.MjData: ...
    @property
    def welds(self) -> Welds: ...
    @property
    def views(self) -> DataViews: ...
    @property
    def tolerance_scale(self) -> float: ...
    @property
    def commands(self) -> Mapping[str, _Command]: ...

    def holding(self, side: str) -> str | None: ...


def holder(env: AttachmentEnv, part: str) -> str | None:
    """The side whose gripper holds ``part`` (a body name), or ``None``."""
    for side in ARM_NAMES:
        if env.holding(side) == part:
            return side
    return None


class _SnapIds(NamedTuple):
    part_site: int
    socket_site: int
    part_body: int
    part_name: str
    socket_body: int
    weld: int


@dataclass(frozen=True)
class SnapFit:
    """A part that snaps into a socket (see the module docstring for the rule).

    ``weld`` joins the part's body and the socket's body (either order).
    With ``seat`` (the default) the weld's target is the exact seated pose
    (the part's site on the socket's site, orientation the nearest symmetric
    equivalent), so an installed part looks the same however it was placed;
    the part moves at most the tolerance, and is seated to within 0.2 mm and
    0.3 degrees about 0.2 s later (friction on the socket slows it).
    Without, the weld holds the pose the part had when it snapped.
    """

    part_site: str
    socket_site: str
    weld: str
    tolerance: Tolerance = SNAP_TOLERANCE
    symmetry: int = 1
    """Rotational symmetry of the part about the socket site's z axis (4 for
    a square peg)."""
    seat: bool = True

    def ids(self, model: mujoco.MjModel) -> _SnapIds:
        """The ids of the part's and the socket's sites and bodies, and the weld's."""
        def resolve(m: mujoco.MjModel) -> _SnapIds:
            part, socket = m.site(self.part_site), m.site(self.socket_site)
            part_body = int(part.bodyid[0])
            eq = m.equality(self.weld).id
            return _SnapIds(part.id, socket.id, part_body, str(m.body(part_body).name),
                            int(socket.bodyid[0]), eq)
        return _resolved(self, model, resolve)

    def part(self, model: mujoco.MjModel) -> str:
        """The part's body name."""
        return self.ids(model).part_name

    def error(self, env: AttachmentEnv) -> tuple[float, float]:
        """Position (m) and angle (rad, modulo the symmetry) error of the part's site."""
        ids = self.ids(env.model)
        return pose_error(env.data, ids.part_site, ids.socket_site, self.symmetry)

    def within_tolerance(self, env: AttachmentEnv) -> bool:
        tol = self.tolerance.scaled(env.tolerance_scale)
        ids = self.ids(env.model)
        # the angle (a search over the symmetric turns) only once the position holds
        if site_distance(env.views, ids.part_site, ids.socket_site) > tol.pos:
            return False
        return tol.holds(*self.error(env))

    def is_snapped(self, env: AttachmentEnv) -> bool:
        return bool(env.views.eq_active[self.ids(env.model).weld])

    def update(self, env: AttachmentEnv) -> bool:
        """Snap the part in if it is free and within tolerance; release it if a
        gripper holds it. Returns whether it snapped in on this call. Call it
        after the grasps are updated, once per control step."""
        held = holder(env, self.part(env.model)) is not None
        if self.is_snapped(env):
            if held:
                self.release(env)
            return False
        if held or not self.within_tolerance(env):
            return False
        if self.seat:
            pos, quat = self.seated_relpose(env)
            env.welds.activate_at(self.weld, pos, quat)
        else:
            env.welds.activate(self.weld)
        return True

    def release(self, env: AttachmentEnv) -> None:
        """Unsnap the part (for perturbations). A part left in place snaps
        back on the next :meth:`update`: move it away too."""
        env.welds.deactivate(self.weld)

    def seated_relpose(self, env: AttachmentEnv) -> tuple[np.ndarray, np.ndarray]:
        """The weld's relative pose with the part exactly seated, turned by the
        symmetric equivalent nearest its current orientation."""
        m, d = env.model, env.data
        ps, ss = m.site(self.part_site), m.site(self.socket_site)
        _, k = _best_turn(_site_quat(d, ps.id), _site_quat(d, ss.id), self.symmetry)
        # part body in socket body frame: q = q_socket_site * turn * q_part_site^-1
        q_part_inv = np.empty(4)
        mujoco.mju_negQuat(q_part_inv, m.site_quat[ps.id])
        q = np.empty(4)
        mujoco.mju_mulQuat(q, m.site_quat[ss.id], _z_turn(k, max(1, self.symmetry)))
        mujoco.mju_mulQuat(q, q.copy(), q_part_inv)
        offset = np.empty(3)
        mujoco.mju_rotVecQuat(offset, m.site_pos[ps.id], q)
        pos = m.site_pos[ss.id] - offset
        b1, b2 = env.welds.bodies(self.weld)
        part_body, socket_body = int(ps.bodyid[0]), int(ss.bodyid[0])
        if (b1, b2) == (socket_body, part_body):
            return pos, q
        if (b1, b2) == (part_body, socket_body):
            q_inv = np.empty(4)
            mujoco.mju_negQuat(q_inv, q)
            inv_pos = np.empty(3)
            mujoco.mju_rotVecQuat(inv_pos, -pos, q_inv)
            return inv_pos, q_inv
        raise ValueError(
            f"snap-fit weld {self.weld!r} must join the bodies of {self.part_site!r} "
            f"and {self.socket_site!r}"
        )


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

    def _views(self, data: mujoco.MjData) -> _ScrewViews:
        """The hinge's qpos and the actuator's ctrl (views of ``data``)."""
        def resolve(d: mujoco.MjData) -> _ScrewViews:
            adr = int(d.model.jnt_qposadr[d.model.joint(self.joint).id])
            act = d.model.actuator(self.actuator).id
            return _ScrewViews(numbers(d.qpos[adr: adr + 1]), numbers(d.ctrl[act: act + 1]))
        return _resolved(self, data, resolve)

    def tightness(self, model: mujoco.MjModel, data: mujoco.MjData) -> float:
        return self._tightness(self._views(data))

    def _tightness(self, views: _ScrewViews) -> float:
        t = views.qpos[0] / (2 * np.pi * self.turns_to_tighten)
        t = 0.0 if 0.0 > t else t  # max, then min
        return 1.0 if 1.0 < t else t

    def is_tight(self, model: mujoco.MjModel, data: mujoco.MjData) -> bool:
        return self.tightness(model, data) >= 1.0

    def set_tightness(self, model: mujoco.MjModel, data: mujoco.MjData, value: float) -> None:
        """Turn the screw to a tightness, at rest (states for tests and perturbations)."""
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"tightness must be in [0, 1], got {value}")
        j = data.joint(self.joint)
        j.qpos[0] = value * 2 * np.pi * self.turns_to_tighten
        j.qvel[0] = 0.0

    def drive(self, model: mujoco.MjModel, data: mujoco.MjData, engaged: bool) -> None:
        """Command the hinge's speed for the next control step: ``speed`` while
        engaged and not yet tight, else zero (the actuator holds it still)."""
        views = self._views(data)
        tight = self._tightness(views) >= 1.0
        views.ctrl[0] = self.speed if engaged and not tight else 0.0


class _ScrewViews(NamedTuple):
    qpos: Numbers
    ctrl: Numbers


def drill_engaged(data: mujoco.MjData, tip_site: int, head_site: int, held: bool,
                  trigger: bool, tolerance: float, max_angle_deg: float | None = None) -> bool:
    """Whether a drill turns a screw: held, trigger pressed, tip on the head
    (within ``tolerance`` metres) and, with ``max_angle_deg``, the bit (the
    tip site's z axis) within that angle of pointing into the screw (against
    the head site's z axis)."""
    if not (held and trigger):
        return False
    if float(np.linalg.norm(data.site_xpos[tip_site] - data.site_xpos[head_site])) > tolerance:
        return False
    if max_angle_deg is None:
        return True
    bit = data.site_xmat[tip_site].reshape(3, 3)[:, 2]
    axis = data.site_xmat[head_site].reshape(3, 3)[:, 2]
    cos = min(max(-float(np.dot(bit, axis)), -1.0), 1.0)
    return bool(np.degrees(np.arccos(cos)) <= max_angle_deg)


@dataclass(frozen=True)
class Drill:
    """A graspable drill: its body (a name in the env's ``graspable``) and tip site."""

    body: str
    tip_site: str
    tolerance: Tolerance = DRILL_TOLERANCE

    def holder(self, env: AttachmentEnv) -> str | None:
        """The side holding the drill, or ``None``."""
        return holder(env, self.body)

    def _site(self, model: mujoco.MjModel, name: str) -> int:
        """The id of the tip site or of a screw's head site."""
        return _resolved(self, model, _SiteIds)[name]

    def tip_distance(self, env: AttachmentEnv, screw: Screw) -> float:
        """Distance from the drill's tip to a screw's head site, in metres."""
        m = env.model
        return site_distance(env.views, self._site(m, self.tip_site),
                             self._site(m, screw.head_site))

    def engaged(self, env: AttachmentEnv, screw: Screw, side: str | None = None) -> bool:
        """Held, its holder's trigger pressed, tip on the screw's head
        (``side``: the holder, when the caller knows it)."""
        side = side or self.holder(env)
        if side is None or not env.commands[side].trigger:
            return False
        tol = self.tolerance.scaled(env.tolerance_scale)
        m = env.model
        return drill_engaged(
            env.data, self._site(m, self.tip_site), self._site(m, screw.head_site),
            held=True, trigger=True, tolerance=tol.pos, max_angle_deg=tol.angle_deg,
        )


class _SiteIds(dict[str, int]):
    """Site ids by name, each looked up on first use."""

    def __init__(self, model: mujoco.MjModel) -> None:
        super().__init__()
        self.model = model

    def __missing__(self, name: str) -> int:
        self[name] = i = self.model.site(name).id
        return i


def drive_screws(env: AttachmentEnv, drill: Drill, screws: Sequence[Screw]) -> Screw | None:
    """Drive the screw the drill is engaged with (the nearest, if several)
    and hold the others still; returns the driven screw, or ``None``. Call it
    once per control step, after the grasps are updated."""
    side = drill.holder(env)
    engaged = [s for s in screws if side is not None and drill.engaged(env, s, side)]
    target = min(engaged, key=lambda s: drill.tip_distance(env, s)) if engaged else None
    for s in screws:
        s.drive(env.model, env.data, s is target)
    return target

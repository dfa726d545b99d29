"""The visibility model: a part is observed only while a camera can see it.

A part counts as visible when, for at least one of the scene's cameras, its
reference point lies inside the camera's field of view (a cone 1.2 times the
camera's vertical field of view) and a ray cast from the camera
(``mujoco.mj_ray``) reaches the part, or passes the point, before any
other geometry. Parts under a flipped chassis or inside a gripper's
footprint disappear; the observation then reports zeros with
``visible = 0``.

One ``mj_ray`` per object and camera tried, not one ``mj_multiRay`` per
camera: ``mj_multiRay`` first computes every geom's bounding angles as
seen from the camera, which in these scenes costs five to ten single rays,
and a camera casts one to three rays a step. A part parked under the floor
(Circuit's hand and glow, out of the scene) casts none: every camera's ray
to it crosses the floor first (see :meth:`Visibility._under_floor`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from ltbench.envs.views import Numbers, numbers


class Visibility:
    """Ray-cast visibility of bodies from a fixed set of cameras.

    ``bodies`` are the rows :meth:`visible` reports by default; :meth:`seen`
    takes the rows of each call (Gear Bot's rows are roles whose bodies
    change). Body 0 (an empty role) is never visible."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[str],
                 bodies: Sequence[int]) -> None:
        self.model = model
        self.bodies = [int(b) for b in bodies]
        self.cam_ids = [model.camera(c).id for c in cameras]
        self.cos_half_fov = [
            math.cos(math.radians(model.cam_fovy[i]) / 2 * 1.2) for i in self.cam_ids
        ]
        parent = model.body_parentid.tolist()
        self.subtree: list[set[int]] = [set() for _ in range(model.nbody)]
        """Per body, the ids of the body and the bodies below it."""
        for b in range(model.nbody):
            a = b
            while a > 0:
                self.subtree[a].add(b)
                a = parent[a]
        self._geom = np.zeros(1, dtype=np.int32)
        self._unit = np.zeros(3)
        self._geom_view, self._unit_view = numbers(self._geom), numbers(self._unit)
        self._geom_body = model.geom_bodyid.tolist()
        self._data: mujoco.MjData | None = None
        self._xpos = np.zeros((0, 3))
        self._cam_pos: list[np.ndarray] = []
        self._cam_mat: list[np.ndarray] = []
        self._geom_xpos = numbers(np.zeros((0, 3)))
        self._first: dict[int, int] = {}
        """Per body, the camera (index) that saw it last: tried first next
        time. The order of the cameras changes no result, only how many
        rays are cast."""
        self._orders = [tuple((first + k) % len(cameras) for k in range(len(cameras)))
                        for first in range(len(cameras))]
        """The cameras in the order tried, by the one tried first."""
        self._floor = _floor(model)
        plane = mujoco.mjtGeom.mjGEOM_PLANE
        self._subtree_geoms = [
            None if any(model.geom_type[g] == plane for g in geoms) else
            [(g, float(model.geom_rbound[g])) for g in geoms]
            for geoms in ([g for g in range(model.ngeom) if self._geom_body[g] in sub]
                          for sub in self.subtree)]
        """Per body, (geom, bounding radius) of the geoms of its subtree
        (``None`` with a plane among them: it has no bound)."""

    def visible(self, data: mujoco.MjData, points: np.ndarray,
                bodies: Sequence[int] | None = None) -> np.ndarray:
        """Per row of ``bodies`` (default: the constructor's), whether its
        point (row of ``points``, (n, 3)) is seen: some camera's ray reaches
        it, or first hits the body or a body below it."""
        rows = self.bodies if bodies is None else [int(b) for b in bodies]
        self._bind(data)
        return np.array(self._seen(data, points.tolist(), rows), dtype=bool)

    def seen(self, data: mujoco.MjData, bodies: np.ndarray) -> list[bool]:
        """:meth:`visible` of ``bodies`` ((n,) ints) at their origins (``data.xpos``)."""
        self._bind(data)
        return self._seen(data, self._xpos.take(bodies, 0).tolist(), bodies.tolist())

    def _bind(self, data: mujoco.MjData) -> None:
        """Keep views of ``data``'s camera poses (valid as long as the data)."""
        if data is not self._data:
            self._data = data
            self._xpos = data.xpos
            self._geom_xpos = numbers(data.geom_xpos)
            self._cam_pos = [data.cam_xpos[c] for c in self.cam_ids]
            self._cam_mat = [data.cam_xmat[c] for c in self.cam_ids]

    def _seen(self, data: mujoco.MjData, points: list[list[float]],
              bodies: Sequence[int]) -> list[bool]:
        # Python floats, and each camera's pose read once, when it is first
        # tried: for a handful of objects numpy's per-call cost would be most
        # of the work. The ray's direction and hit are passed through
        # memoryviews of the arrays mj_ray takes.
        cams: list[tuple[float, ...] | None] = [None] * len(self.cam_ids)
        unit, geom = self._unit_view, self._geom_view
        unit_array, geom_array = self._unit, self._geom
        subtree, geom_body, first, orders = self.subtree, self._geom_body, self._first, self._orders
        model, cam_pos, ray, sqrt = self.model, self._cam_pos, mujoco.mj_ray, math.sqrt
        floor = self._floor
        out = []
        for body, (px, py, pz) in zip(bodies, points, strict=True):
            seen = False
            if body != 0 and not (floor is not None and pz < floor.z - _MARGIN
                                  and self._under_floor(body, px, py, pz, cams)):
                for k in orders[first.get(body, 0)]:
                    cam = cams[k]
                    if cam is None:
                        mat = self._cam_mat[k].tolist()
                        cam = cams[k] = (*cam_pos[k].tolist(), -mat[2], -mat[5], -mat[8],
                                         self.cos_half_fov[k])
                    ox, oy, oz, fx, fy, fz, cos_half = cam
                    vx = px - ox
                    vy = py - oy
                    vz = pz - oz
                    dist = sqrt(vx * vx + vy * vy + vz * vz)
                    if dist < 1e-9 or vx * fx + vy * fy + vz * fz < cos_half * dist:
                        continue
                    unit[0] = vx / dist
                    unit[1] = vy / dist
                    unit[2] = vz / dist
                    depth = ray(model, data, cam_pos[k], unit_array, None, 1, -1, geom_array)
                    hit = geom[0]
                    if hit < 0 or depth >= dist - 1e-4 or geom_body[hit] in subtree[body]:
                        seen = True
                        first[body] = k
                        break
            out.append(seen)
        return out

    def _under_floor(self, body: int, px: float, py: float, pz: float,
                     cams: list[tuple[float, ...] | None]) -> bool:
        """Whether the point, under the floor, is one that no camera sees
        (``cams``: the cameras' poses, filled in here): every camera is above
        the floor, its segment to the point crosses the floor plane inside
        the plane's rectangle more than the 0.1 mm tolerance before the
        point, and the body's geoms lie wholly under the floor. ``mj_ray``
        then hits the floor, or something nearer, which is above the floor
        and so not the body's: the body is not seen, and no ray need be cast.
        The margins dwarf the rays' rounding."""
        floor = self._floor
        assert floor is not None
        if floor.alpha[0][floor.alpha[1]] == 0:  # a transparent floor: rays pass through
            return False
        geoms = self._subtree_geoms[body]
        if geoms is None or any(self._geom_xpos[g, 2] + r >= floor.z - _MARGIN
                                for g, r in geoms):
            return False
        for k, cam in enumerate(cams):
            if cam is None:
                mat = self._cam_mat[k].tolist()
                cam = cams[k] = (*self._cam_pos[k].tolist(), -mat[2], -mat[5], -mat[8],
                                 self.cos_half_fov[k])
            ox, oy, oz = cam[0], cam[1], cam[2]
            if oz <= floor.z + _MARGIN:
                return False
            t = (oz - floor.z) / (oz - pz)  # where the segment crosses the floor's height
            if (abs(ox + t * (px - ox)) > floor.half_x - _MARGIN
                    or abs(oy + t * (py - oy)) > floor.half_y - _MARGIN):
                return False
            vx, vy, vz = px - ox, py - oy, pz - oz
            if (1.0 - t) * math.sqrt(vx * vx + vy * vy + vz * vz) <= 1e-4 + _MARGIN:
                return False
        return True


_MARGIN = 1e-6
"""Metres of room left to the rays' rounding by :meth:`Visibility._under_floor`."""


class _Floor(NamedTuple):
    z: float
    half_x: float
    half_y: float
    alpha: tuple[Numbers, tuple[int, int]]
    """Where the plane's alpha is, its material's or its own (read when
    used: a ray passes a transparent geom)."""


def _floor(model: mujoco.MjModel) -> _Floor | None:
    """The lowest upward-facing plane of the world body (the floor), or ``None``."""
    floors = []
    for g in range(model.ngeom):
        if (model.geom_type[g] != mujoco.mjtGeom.mjGEOM_PLANE or model.geom_bodyid[g] != 0
                or model.geom_quat[g].tolist() != [1.0, 0.0, 0.0, 0.0]):
            continue
        hx, hy = (float(h) if h > 0 else math.inf for h in model.geom_size[g, :2])
        mat = int(model.geom_matid[g])
        alpha = ((numbers(model.mat_rgba), (mat, 3)) if mat >= 0
                 else (numbers(model.geom_rgba), (g, 3)))
        floors.append(_Floor(float(model.geom_pos[g, 2]), hx, hy, alpha))
    return min(floors, key=lambda f: f.z, default=None)

"""The visibility model: a part is observed only while a camera can see it.

A part counts as visible when, for at least one of the scene's cameras, its
reference point lies inside the camera's field of view (a cone 1.2 times the
camera's vertical field of view) and a ray cast from the camera
(``mujoco.mj_ray``) reaches the part, or passes the point, before any
other geometry. Parts under a flipped chassis or inside a gripper's
footprint disappear; the observation then reports zeros with
``visible = 0``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import mujoco
import numpy as np


class Visibility:
    """Ray-cast visibility of a list of bodies from a fixed set of cameras.

    ``bodies`` is a fixed list, or a function read anew at each call (Gear
    Bot's rows are roles whose bodies change); body 0 (an empty role) is
    never visible."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[str],
                 bodies: Sequence[int] | Callable[[], Sequence[int]]) -> None:
        self.model = model
        self.cam_ids = [model.camera(c).id for c in cameras]
        self.cos_half_fov = [
            math.cos(math.radians(model.cam_fovy[i]) / 2 * 1.2) for i in self.cam_ids
        ]
        self._bodies = bodies if callable(bodies) else [int(b) for b in bodies]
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
        self._geom_body = model.geom_bodyid.tolist()

    def _current(self) -> Sequence[int]:
        return self._bodies() if callable(self._bodies) else self._bodies

    @property
    def bodies(self) -> np.ndarray:
        return np.asarray(self._current(), dtype=int)

    def visible(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Per object, whether its point (row of ``points``, (n, 3)) is seen:
        some camera's ray reaches it, or first hits the object's own body or
        a body below it.

        Written with Python floats and one read of the cameras' poses: for a
        handful of objects numpy's per-call cost would be most of the work.
        """
        bodies = self._current()
        pts = points.tolist()
        seen = [b == 0 for b in bodies]  # no ray for an empty role; reported unseen below
        unseen = seen.count(False)
        cam_pos, cam_mat = data.cam_xpos.tolist(), data.cam_xmat.tolist()
        unit, geom = self._unit, self._geom
        for cam, cos_half in zip(self.cam_ids, self.cos_half_fov, strict=True):
            if not unseen:
                break
            ox, oy, oz = cam_pos[cam]
            mat = cam_mat[cam]
            fx, fy, fz = -mat[2], -mat[5], -mat[8]
            for i, (px, py, pz) in enumerate(pts):
                if seen[i]:
                    continue
                vx, vy, vz = px - ox, py - oy, pz - oz
                dist = math.sqrt(vx * vx + vy * vy + vz * vz)
                if dist < 1e-9 or vx * fx + vy * fy + vz * fz < cos_half * dist:
                    continue
                unit[:] = (vx / dist, vy / dist, vz / dist)
                depth = mujoco.mj_ray(self.model, data, data.cam_xpos[cam], unit, None, 1, -1,
                                      geom)
                hit = int(geom[0])
                if hit < 0 or depth >= dist - 1e-4 or self._geom_body[hit] in self.subtree[
                        bodies[i]]:
                    seen[i] = True
                    unseen -= 1
        return np.array([s and b != 0 for s, b in zip(seen, bodies, strict=True)], dtype=bool)

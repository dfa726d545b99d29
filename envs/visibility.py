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
from collections.abc import Sequence

import mujoco
import numpy as np


class Visibility:
    """Ray-cast visibility of a fixed list of bodies from a fixed set of cameras."""

    def __init__(self, model: mujoco.MjModel, cameras: Sequence[str],
                 bodies: Sequence[int]) -> None:
        self.model = model
        self.cam_ids = [model.camera(c).id for c in cameras]
        self.cos_half_fov = [
            float(np.cos(np.radians(model.cam_fovy[i]) / 2 * 1.2)) for i in self.cam_ids
        ]
        self.bodies = np.asarray(bodies, dtype=int)
        # member[i, b]: body b is object i's body or one of its descendants.
        self.member = np.zeros((len(bodies), model.nbody), dtype=bool)
        for b in range(model.nbody):
            a = b
            while a > 0:
                self.member[self.bodies == a, b] = True
                a = int(model.body_parentid[a])
        n = max(1, len(bodies))
        self._geom = np.zeros(n, dtype=np.int32)
        self._unit = np.zeros(3)
        self._geom_body = model.geom_bodyid.tolist()
        self._members = [set(np.flatnonzero(row).tolist()) for row in self.member]
        """Per object, the ids of its body and the bodies below it (``member``'s rows)."""

    def visible(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """Per object, whether its point (row of ``points``, (n, 3)) is seen.

        Written with Python floats and one read of the cameras' poses: for a
        handful of objects numpy's per-call cost would be most of the work.
        """
        pts = points.tolist()
        seen = [False] * len(pts)
        unseen = len(pts)
        cam_pos, cam_mat = data.cam_xpos.tolist(), data.cam_xmat.tolist()
        unit, geom = self._unit, self._geom[:1]
        for cam, cos_half in zip(self.cam_ids, self.cos_half_fov, strict=True):
            ox, oy, oz = cam_pos[cam]
            mat = cam_mat[cam]
            fx, fy, fz = -mat[2], -mat[5], -mat[8]
            origin = None
            for i, (px, py, pz) in enumerate(pts):
                if seen[i]:
                    continue
                vx, vy, vz = px - ox, py - oy, pz - oz
                dist = math.sqrt(vx * vx + vy * vy + vz * vz)
                if dist < 1e-9 or vx * fx + vy * fy + vz * fz < cos_half * dist:
                    continue
                if origin is None:
                    origin = self._origin_of(cam, data)
                unit[:] = (vx / dist, vy / dist, vz / dist)
                depth = mujoco.mj_ray(self.model, data, origin, unit, None, 1, -1, geom)
                hit = int(geom[0])
                if hit < 0 or depth >= dist - 1e-4 or self._geom_body[hit] in self._members[i]:
                    seen[i] = True
                    unseen -= 1
            if not unseen:
                break
        return np.array(seen, dtype=bool)

    def _origin_of(self, cam: int, data: mujoco.MjData) -> np.ndarray:
        return data.cam_xpos[cam]

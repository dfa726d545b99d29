"""The visibility model: a part is observed only while a camera can see it.

A part counts as visible when, for at least one of the scene's cameras, its
reference point lies inside the camera's field of view and a ray cast from
the camera (``mujoco.mj_ray``) reaches the part before any other geometry.
Parts under a flipped chassis or inside a gripper's footprint disappear; the
observation then reports zeros with ``visible = 0``.
"""

from __future__ import annotations

import mujoco
import numpy as np


class Visibility:
    """Ray-cast visibility from a fixed set of cameras."""

    def __init__(self, model: mujoco.MjModel, cameras: list[str]) -> None:
        self.model = model
        self.cam_ids = [model.camera(c).id for c in cameras]
        self.cos_half_fov = [
            float(np.cos(np.radians(model.cam_fovy[i]) / 2 * 1.2)) for i in self.cam_ids
        ]
        self._geom = np.zeros(1, dtype=np.int32)

    def visible(self, data: mujoco.MjData, body: int, point: np.ndarray) -> bool:
        """Whether ``point`` on ``body`` is seen by any camera."""
        for cam, cos_half in zip(self.cam_ids, self.cos_half_fov, strict=True):
            origin = data.cam_xpos[cam]
            vec = point - origin
            dist = float(np.linalg.norm(vec))
            if dist < 1e-6:
                continue
            forward = -data.cam_xmat[cam].reshape(3, 3)[:, 2]
            if float(np.dot(forward, vec)) / dist < cos_half:
                continue
            depth = mujoco.mj_ray(self.model, data, origin, vec / dist, None, 1, -1, self._geom)
            hit = int(self._geom[0])
            if hit < 0 or depth >= dist - 1e-4 or self._is_part_of(
                int(self.model.geom_bodyid[hit]), body
            ):
                return True
        return False

    def _is_part_of(self, hit_body: int, body: int) -> bool:
        while hit_body > 0:
            if hit_body == body:
                return True
            hit_body = int(self.model.body_parentid[hit_body])
        return False

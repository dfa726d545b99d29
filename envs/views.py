"""Number-at-a-time access to ``MjData``, for the per-step Python.

A control step reads and writes a few dozen numbers of the simulator one at
a time (a joint's position, a weld's flag, a body's height). Indexing a
numpy array for one number costs about as much as a small numpy operation;
indexing a ``memoryview`` of the same memory gives the Python float or int
directly, at a tenth of the cost, and writing one writes ``MjData``.

MuJoCo allocates an ``MjData``'s arrays once, with it, so the views stay
valid as long as the data does (they keep it alive).
"""

from __future__ import annotations

from typing import Protocol, cast

import mujoco
import numpy as np


class Numbers(Protocol):
    """A memoryview of a numeric array, as the env code uses it: items read
    as numbers and written from them (``memoryview``'s own type stubs know
    only bytes-like items)."""

    def __getitem__(self, key: int | tuple[int, int]) -> float: ...

    def __setitem__(self, key: int | tuple[int, int], value: float) -> None: ...

    def tobytes(self) -> bytes: ...


def numbers(array: np.ndarray) -> Numbers:
    """A memoryview of ``array`` (C-contiguous): writes go to the array."""
    return cast(Numbers, array.data)


class DataViews:
    """Memoryviews of the ``MjData`` arrays the control step touches, indexed
    like the arrays: ``qpos[i]``, ``xpos[body, 2]``, ``eq_active[eq] = 1``."""

    def __init__(self, data: mujoco.MjData) -> None:
        # joints and actuators; bodies; sites; the arms' mocap targets; welds
        self.qpos, self.qvel, self.ctrl = numbers(data.qpos), numbers(data.qvel), numbers(data.ctrl)
        self.xpos, self.xmat = numbers(data.xpos), numbers(data.xmat)
        self.site_xpos = numbers(data.site_xpos)
        self.mocap_pos, self.mocap_quat = numbers(data.mocap_pos), numbers(data.mocap_quat)
        self.eq_active = numbers(data.eq_active)

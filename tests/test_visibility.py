"""The visibility model: which objects a camera sees, and the rays it casts.

Circuit parks its demonstration hand and its glow marker under the floor
while the robot works; the visibility model decides those rows without
casting rays (``Visibility._under_floor``). These tests hold that shortcut
to what the rays say.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import mujoco
import numpy as np
import pytest

import ltbench
from ltbench.envs.circuit import PARKED_BELOW


@pytest.fixture
def circuit() -> Iterator[Any]:
    env = ltbench.make("Circuit-v0", control_hz=10)
    env.reset(seed=0)
    yield env.unwrapped
    env.close()


def _seen_by_rays(u: Any) -> list[bool]:
    """Every object decided by casting rays (the shortcut switched off)."""
    vis, floor = u.visibility, u.visibility._floor
    vis._floor = None
    try:
        return vis.seen(u.data, u._observed_bodies())
    finally:
        vis._floor = floor


def _rays_cast(u: Any, monkeypatch: pytest.MonkeyPatch) -> int:
    count = [0]
    ray = mujoco.mj_ray

    def counted(*args: Any) -> float:
        count[0] += 1
        return ray(*args)

    monkeypatch.setattr(mujoco, "mj_ray", counted)
    u.visibility.seen(u.data, u._observed_bodies())
    monkeypatch.setattr(mujoco, "mj_ray", ray)
    return count[0]


def test_parts_under_the_floor_are_unseen_as_the_rays_say(circuit: Any) -> None:
    names = [circuit.model.body(b).name for b in circuit._observed_bodies()]
    for _ in range(60):
        obs, *_ = circuit.step(circuit.expert_action())
        assert circuit.visibility.seen(circuit.data, circuit._observed_bodies()) == (
            _seen_by_rays(circuit))
    unseen = {name for name, v in zip(names, obs["objects"][:, 7], strict=True) if not v}
    assert unseen == {"hand", "glow"}
    for name in ("hand", "glow"):
        assert circuit.data.body(name).xpos.tolist() == list(PARKED_BELOW)


def test_parts_under_the_floor_cast_no_rays(circuit: Any,
                                             monkeypatch: pytest.MonkeyPatch) -> None:
    circuit.step(circuit.expert_action())
    with_shortcut = _rays_cast(circuit, monkeypatch)
    floor = circuit.visibility._floor
    circuit.visibility._floor = None
    try:
        without = _rays_cast(circuit, monkeypatch)
    finally:
        circuit.visibility._floor = floor
    assert without - with_shortcut >= 2  # at least one camera's ray for each


def test_a_transparent_floor_leaves_it_to_the_rays(circuit: Any) -> None:
    floor = circuit.model.geom("floor")
    rgba = (circuit.model.mat_rgba[floor.matid[0]] if floor.matid[0] >= 0 else floor.rgba)
    rgba[3] = 0.0
    circuit.step(circuit.expert_action())
    assert circuit.visibility.seen(circuit.data, circuit._observed_bodies()) == (
        _seen_by_rays(circuit))


def test_the_shortcut_needs_the_whole_body_under_the_floor(circuit: Any) -> None:
    """A body whose point is under the floor but whose geoms reach above it
    is decided by the rays (here: the hand lowered half into the floor)."""
    hand = circuit.model.body("hand")
    circuit.data.mocap_pos[hand.mocapid[0]] = (0.3, -0.35, -0.01)
    mujoco.mj_forward(circuit.model, circuit.data)
    u, vis = circuit, circuit.visibility
    rows = u._observed_bodies()
    row = rows.tolist().index(hand.id)
    points = u.data.xpos.take(rows, 0).tolist()
    assert points[row][2] < 0
    assert not vis._under_floor(hand.id, *points[row], [None] * len(vis.cam_ids))
    assert vis.seen(u.data, rows) == _seen_by_rays(u)


def test_visible_takes_points_and_rows(circuit: Any) -> None:
    """``visible`` answers for given points, as ``seen`` does at the bodies' origins."""
    rows = circuit._observed_bodies()
    points = circuit.data.xpos[rows]
    np.testing.assert_array_equal(circuit.visibility.visible(circuit.data, points, rows),
                                  circuit.visibility.seen(circuit.data, rows))

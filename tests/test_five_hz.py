"""The tasks at 5 Hz, the small preset's control rate: each expert completes a
whole episode, and the memory probe's distances point at the evidence.

At 5 Hz the expert moves in steps of up to 2.4 cm and corners at 9 mm a
step: the rate at which a braking step that overshot its waypoint left Pup
Go Car's expert oscillating above it until the time limit.
"""

from __future__ import annotations

import numpy as np
import pytest

from ltbench.evaluation import decisions
from ltbench.evaluation.rollout import run_episodes

HZ = 5


@pytest.mark.parametrize(("task", "mode"), [
    ("Relay-v0", "language"), ("PupGoCar-v0", "language"), ("Circuit-v0", "language"),
    ("Circuit-v0", "one_shot"), ("GearBot-v1", "language"),
])
def test_expert_completes_a_whole_episode_at_5_hz(task: str, mode: str) -> None:
    # seed 3: a seed on which Pup Go Car's expert hovered above the roof before the fix
    r = next(run_episodes(task, "expert", seed=3, mode=mode, env_kwargs={"control_hz": HZ}))
    assert r.success and r.score == 1.0, (r.stages, r.steps)


@pytest.fixture(scope="module")
def gear_bot() -> decisions.ProbeSet:
    return decisions.ProbeSet.collect("GearBot-v1", [1_000_000], control_hz=HZ)


def test_gear_bot_side_decisions_lie_hundreds_of_steps_after_the_flip(
        gear_bot: decisions.ProbeSet) -> None:
    """The decision after the last wheel of a side (flip 2 after A2, the head
    after B2) is told apart only by what happened since the most recent
    flip: its distance is in the hundreds of steps, back into the stage
    after that flip, never before the flip itself."""
    names = gear_bot.stage_names
    stage = gear_bot.episodes[0].trajectory.stage
    after_flip = {"flip_2": int(np.flatnonzero(stage >= names.index("gear_a"))[0]),
                  "head": int(np.flatnonzero(stage >= names.index("gear_b"))[0])}
    side = [d for d in gear_bot.decisions if names[d.stage] in after_flip]
    assert {names[d.stage] for d in side} == {"flip_2", "head"}
    for d in side:
        assert d.distance is not None and d.distance >= 200, d
        evidence = d.timestep - d.distance
        flip_done = after_flip[names[d.stage]]
        assert flip_done <= evidence < flip_done + (d.timestep - flip_done) // 2, (d, flip_done)

"""Registry entries for every task (the ``ltbench.tasks`` entry-point group).

Kept apart from the task modules so that listing tasks imports no simulator.
"""

from __future__ import annotations

from ltbench.types import TaskSpec

RELAY = TaskSpec(
    id="ltbench/Relay-v0",
    entry_point="envs.relay:RelayEnv",
    modes=("language",),
    hooks=("push_gripper",),
    n_configs=1,
    split_sizes={"train": 1, "test": 1},
    episode_seconds=32.0,
    default_control_hz=30,
    description="Tap pad A, pad B, pad A again, then press the button; the pads "
    "look the same before and after a tap.",
)

ALL = [RELAY]

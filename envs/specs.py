"""Registry entries for every task (the ``ltbench.tasks`` entry-point group).

Kept apart from the task modules so that listing tasks imports no simulator.
"""

from __future__ import annotations

from ltbench.core.types import TaskSpec

RELAY = TaskSpec(
    id="ltbench/Relay-v0",
    entry_point="ltbench.envs.relay:RelayEnv",
    modes=("language",),
    hooks=("push_gripper",),
    n_configs=1,
    split_sizes={"train": 1, "test": 1},
    episode_seconds=32.0,
    default_control_hz=30,
    description="Tap pad A, pad B, pad A again, then press the button; the pads "
    "look the same before and after a tap.",
)

PUP_GO_CAR = TaskSpec(
    id="ltbench/PupGoCar-v0",
    entry_point="ltbench.envs.pup_go_car:PupGoCarEnv",
    modes=("language",),
    hooks=("remove_roof", "remove_tire"),
    n_configs=1,
    split_sizes={"train": 1, "test": 1},
    episode_seconds=180.0,
    default_control_hz=30,
    description="Assemble the roof and first wheel of a model car: 14 rubric milestones.",
)

CIRCUIT = TaskSpec(
    id="ltbench/Circuit-v0",
    entry_point="ltbench.envs.circuit:CircuitEnv",
    modes=("language", "one_shot"),
    hooks=("remove_component",),
    n_configs=80,
    split_sizes={"train": 20, "test": 60},
    episode_seconds=90.0,
    default_control_hz=30,
    description="Assemble 2 or 3 circuit components in a given order; one-shot mode shows "
    "the target only in a demonstration.",
)

GEAR_BOT = TaskSpec(
    id="ltbench/GearBot-v1",
    entry_point="ltbench.envs.gear_bot:GearBotEnv",
    modes=("language",),
    hooks=("remove_wheel",),
    n_configs=1,
    split_sizes={"train": 1, "test": 1},
    episode_seconds=450.0,
    default_control_hz=30,
    description="Flip a symmetric chassis twice, mount a gear and two wheels on each side "
    "from a one-at-a-time feeder, put the head on and drive it with the remote: ten events.",
)

ALL = [RELAY, PUP_GO_CAR, CIRCUIT, GEAR_BOT]
"""The registered tasks: those whose scripted expert passes ``ltbench
verify``. Each task's docstring and the README say how far its aliasing
proofs (``audit``, ``probe-stage``) hold."""

"""Scale presets (DESIGN 6): what fits a laptop CPU and what the paper ran.

A preset picks the control rate, the context lengths of a sweep, the model
size and the evaluation episodes. ``tiny`` is a smoke test; ``small`` runs on
a laptop; ``paper`` is the paper's setting.
"""

from __future__ import annotations

from dataclasses import dataclass

from ltbench.core.errors import UnknownNameError


@dataclass(frozen=True)
class Preset:
    name: str
    control_hz: int
    context_lengths: tuple[int, ...]
    post_training_context: int
    d_model: int
    blocks: int
    chunk: int
    registers: int
    eval_episodes: dict[str, int]
    training_seeds: int
    note: str

    def __post_init__(self) -> None:
        if self.post_training_context not in self.context_lengths and self.name != "paper":
            raise ValueError(
                f"preset {self.name}: post_training_context {self.post_training_context} "
                f"not in context_lengths {self.context_lengths}"
            )


PRESETS = {
    "tiny": Preset(
        "tiny", 5, (4, 16, 64), 16, 64, 2, 4, 4, {"Relay-v0": 20}, 1,
        "smoke test: Relay only; plots say so on their face",
    ),
    # small is sized to what a 2-core CPU trains in a session: 5 Hz (the
    # assembly tasks' memory demands, README "Memory demand", reach 500 to
    # 630 steps back at 5 Hz; at 10 Hz they double), the tiny model, and
    # context lengths that bracket those demands, each capped at the task's
    # episode length by the sweep (Relay's 160 steps at 5 Hz). The earlier
    # small (10 Hz, d 128, 4 blocks, chunk 8, 16 registers, contexts 16 to
    # 256) measured 4.2 to 4.5 s a step for a sequence policy at context 64
    # on one thread: 3.5 hours a training, 25 core-hours for the preset.
    "small": Preset(
        "small", 5, (16, 128, 1024), 128, 64, 2, 4, 4,
        {"Relay-v0": 20, "PupGoCar-v0": 10, "Circuit-v0": 20, "GearBot-v1": 10}, 1,
        "a 2-core CPU: Relay in full, assembly tasks through expert-prefix takeovers "
        "at their aliased decisions and the probe",
    ),
    "paper": Preset(
        "paper", 30, tuple(128 * 2**i for i in range(7)), 1024, 1024, 16, 16, 16,
        {"PupGoCar-v0": 20, "Circuit-v0": 20, "GearBot-v1": 10, "Circuit-v0/one_shot": 10}, 3,
        "the paper's setting: full assembly episodes; needs GPUs",
    ),
}


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise UnknownNameError("preset", name, PRESETS)
    return PRESETS[name]

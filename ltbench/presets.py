"""Scale presets (DESIGN 6): what fits a laptop CPU and what the paper ran.

A preset picks the control rate, the context lengths of a sweep, the model
size and the evaluation episodes. ``tiny`` is a smoke test; ``small`` runs on
a laptop; ``paper`` is the paper's setting.
"""

from __future__ import annotations

from dataclasses import dataclass

from ltbench.errors import UnknownNameError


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
    "small": Preset(
        "small", 10, (16, 64, 256), 64, 128, 4, 8, 16,
        {"Relay-v0": 20, "PupGoCar-v0": 20, "Circuit-v0": 20, "GearBot-v0": 20}, 3,
        "laptop: Relay in full, assembly tasks through expert-prefix episodes and the probe",
    ),
    "paper": Preset(
        "paper", 30, tuple(128 * 2**i for i in range(7)), 1024, 1024, 16, 16, 16,
        {"PupGoCar-v0": 20, "Circuit-v0": 20, "GearBot-v0": 10, "Circuit-v0/one_shot": 10}, 3,
        "the paper's setting: full assembly episodes; needs GPUs",
    ),
}


def preset(name: str) -> Preset:
    if name not in PRESETS:
        raise UnknownNameError("preset", name, PRESETS)
    return PRESETS[name]

"""Seed rules: collection seeds and evaluation seeds never overlap, so no
policy is scored on a layout it was trained on."""

from __future__ import annotations

from ltbench.core.errors import ConfigError

COLLECTION_SEED_START = 0
COLLECTION_SEED_STOP = 1_000_000
"""Collection seeds lie in ``[COLLECTION_SEED_START, COLLECTION_SEED_STOP)``."""
EVAL_SEED_START = 1_000_000
"""Evaluation seeds start here: they never overlap collection seeds."""


def check_collection_seeds(seed: int, episodes: int) -> None:
    """Raise unless seeds ``seed .. seed + episodes - 1`` are collection seeds."""
    last = seed + episodes - 1
    if seed < COLLECTION_SEED_START or last >= COLLECTION_SEED_STOP:
        raise ConfigError(
            f"collection seeds must lie in [{COLLECTION_SEED_START}, {COLLECTION_SEED_STOP}) "
            f"(evaluation seeds start at {EVAL_SEED_START}); got {seed}..{last}"
        )


def check_eval_seeds(seed: int, episodes: int = 1) -> None:
    """Raise unless seeds ``seed .. seed + episodes - 1`` are evaluation seeds."""
    if seed < EVAL_SEED_START:
        raise ConfigError(
            f"evaluation seeds start at {EVAL_SEED_START} (below it are collection seeds); "
            f"got {seed}..{seed + episodes - 1}"
        )

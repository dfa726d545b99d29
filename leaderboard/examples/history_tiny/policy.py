"""ltbench's history baseline (tiny, trained on Relay), rebuilt from its weights
file as ``single_step_tiny/policy.py`` explains."""

from ltbench.leaderboard.weights import make

__all__ = ["make"]

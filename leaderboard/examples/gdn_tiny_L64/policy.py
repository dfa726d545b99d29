"""ltbench's gdn baseline at context 64 (tiny, trained on Relay), rebuilt from its weights
file as ``single_step_tiny/policy.py`` explains."""

from ltbench.leaderboard.weights import make

__all__ = ["make"]

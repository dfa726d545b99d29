"""The leaderboard: submissions, validation, sandboxed evaluation, rendering.

Empty until the leaderboard issue lands; it adds its CLI commands through
the ``ltbench.commands`` entry-point group.
"""

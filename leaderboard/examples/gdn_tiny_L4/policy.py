"""A reference submission: an ltbench baseline, loaded from one safetensors file.

The weights file holds the model's tensors and, in its metadata, the
checkpoint's record (the policy's registered name, model config, control
rate and what it was trained on); :func:`leaderboard.weights.make` rebuilds
that policy from it. Trained on Relay only: for another task it raises, and
the board records that task's episodes as failures naming the reason.
"""

from leaderboard.weights import make

__all__ = ["make"]

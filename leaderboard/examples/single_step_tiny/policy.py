"""An example submission: ltbench's single-step baseline, loaded from safetensors.

The weights file holds the model's tensors; its safetensors metadata holds
the checkpoint's record (the policy name, model config, control rate and
what it was trained on), so one file is the whole checkpoint. Any policy
trained with ``ltbench train`` is submitted this way: ``export_weights.py``
beside this file (or ``python -m ltbench.leaderboard.weights``) writes the file from
a checkpoint, and :func:`ltbench.leaderboard.weights.make`, the factory named here,
rebuilds the policy its record names.

The factory is called once per task. This model was trained on Relay only;
for another task it raises, and the leaderboard records that task's
episodes as failures that name the reason.
"""

from ltbench.leaderboard.weights import make

__all__ = ["make"]

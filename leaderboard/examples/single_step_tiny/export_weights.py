"""Write this example's weights file from an ``ltbench train`` checkpoint.

    python export_weights.py CHECKPOINT_DIR TASK weights/relay.safetensors

The tensors are the checkpoint's ``model.safetensors``; the file's metadata
carries the checkpoint's ``config.json`` and the task, which
:func:`ltbench.leaderboard.weights.make` reads back (:func:`ltbench.leaderboard.weights.export`).
"""

import sys

from ltbench.leaderboard.weights import export

if __name__ == "__main__":
    print(export(sys.argv[1], sys.argv[2], sys.argv[3]))

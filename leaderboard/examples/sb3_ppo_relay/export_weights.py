"""Write a stable-baselines3 PPO model's weights as this example's safetensors file.

    python export_weights.py MODEL.zip TASK weights/relay_ppo.safetensors

Stable-baselines3 saves a zip of pickles, which the leaderboard never loads.
This script runs on the submitter's machine: it loads the zip there
(``PPO.load``), and writes the policy network's tensors (``state_dict``) with
what ``policy.py`` needs to rebuild the network in the file's metadata: the
task, the network's layout (``net_arch``, activation) and the flattened
observation's size. The model must have been trained on
``ltbench.core.wrappers.FlattenForSB3`` (``state`` or ``privileged`` observations:
one ``Box``), with PPO's Gaussian policy (no gSDE).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from safetensors.torch import save_file

META_KEY = "ltbench_sb3"


def export(model_zip: Path, task: str, out: Path) -> None:
    from stable_baselines3 import PPO

    model = PPO.load(str(model_zip), device="cpu")
    policy = model.policy
    if getattr(policy, "use_sde", False):
        raise SystemExit("this export handles PPO without gSDE (use_sde=False)")
    shape = model.observation_space.shape or ()
    if len(shape) != 1:
        raise SystemExit(f"the model reads {model.observation_space}: train it on "
                         "FlattenForSB3 with obs_mode 'state' or 'privileged' (one Box)")
    meta = {"task": task, "algo": "PPO", "net_arch": policy.net_arch,
            "activation": policy.activation_fn.__name__, "state_size": int(shape[0])}
    tensors = {k: v.detach().contiguous() for k, v in policy.state_dict().items()}
    out.parent.mkdir(parents=True, exist_ok=True)
    save_file(tensors, str(out), metadata={META_KEY: json.dumps(meta)})


if __name__ == "__main__":
    if len(sys.argv) != 4:
        raise SystemExit(__doc__)
    export(Path(sys.argv[1]), sys.argv[2], Path(sys.argv[3]))

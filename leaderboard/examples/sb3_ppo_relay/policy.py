"""An example submission: a stable-baselines3 PPO policy, loaded from safetensors.

``export_weights.py`` beside this file turns a ``PPO.save`` zip (pickles,
which the leaderboard refuses) into ``weights/relay_ppo.safetensors``: the
policy network's tensors, with its layout in the file's metadata. Here the
network is rebuilt from that layout (stable-baselines3's
``ActorCriticPolicy``), its tensors loaded, and each observation flattened
as ``ltbench.core.wrappers.FlattenForSB3`` flattened it in training
(``ltbench.core.wrappers.StateFlattener``); ``ltbench.core.policy.PredictPolicy`` then
serves it as any ``sb3`` model.

The committed weights are PPO after 2,048 environment steps on Relay at
5 Hz: an example of the route, not a good policy.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch
from gymnasium import spaces
from safetensors import safe_open
from safetensors.torch import load_file

from ltbench.core.policy import PredictPolicy
from ltbench.core.registry import task_id
from ltbench.core.types import ACTION_DIM
from ltbench.core.wrappers import StateFlattener

META_KEY = "ltbench_sb3"


class Rebuilt:
    """The rebuilt network with ``predict`` and ``policy``, as an SB3 model has."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.observation_space = policy, policy.observation_space

    def predict(self, obs: np.ndarray, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        return self.policy.predict(obs, state, episode_start, deterministic)


def make(*, task: str, num_envs: int, weights: list[Path],
         observation_space: spaces.Dict, **_: Any) -> PredictPolicy:
    from stable_baselines3.common.policies import ActorCriticPolicy

    [path] = weights
    with safe_open(str(path), "pt") as f:
        meta = json.loads((f.metadata() or {})[META_KEY])
    if task_id(meta["task"]) != task:
        raise ValueError(f"{path.name} was trained on {meta['task']}, not {task}")
    flattener = StateFlattener(observation_space)
    if flattener.state_space.shape != (meta["state_size"],):
        raise ValueError(f"{path.name} reads a state of {meta['state_size']} values; "
                         f"FlattenForSB3 gives {flattener.state_space.shape} here")
    policy = ActorCriticPolicy(
        flattener.state_space, spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32),
        lr_schedule=lambda _: 0.0, net_arch=meta["net_arch"],
        activation_fn=getattr(torch.nn, meta["activation"]))
    policy.load_state_dict(load_file(str(path)))
    policy.set_training_mode(False)
    return PredictPolicy(Rebuilt(policy), num_envs, name="sb3-PPO", flatten=flattener)

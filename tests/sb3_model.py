"""An untrained stable-baselines3 PPO on Relay, saved once per test process."""

from __future__ import annotations

import atexit
import functools
import shutil
import tempfile
from pathlib import Path

import gymnasium as gym

import ltbench


@functools.cache
def sb3_checkpoint() -> str:
    """PPO on Relay's array observations (the instruction is text, which PPO cannot read)."""
    from stable_baselines3 import PPO

    env = gym.wrappers.FilterObservation(ltbench.make("ltbench/Relay-v0"),
                                         ["objects", "phase", "proprio"])
    folder = tempfile.mkdtemp(prefix="ltbench-sb3-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = Path(folder) / "ppo.zip"
    PPO("MultiInputPolicy", env, n_steps=64, batch_size=64, seed=0, device="cpu").save(path)
    env.close()
    return str(path)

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


@functools.cache
def sb3_flat_checkpoint() -> str:
    """PPO trained a few hundred steps on ``FlattenForSB3`` (Relay, state, 5 Hz)."""
    from stable_baselines3 import PPO

    from ltbench.core.wrappers import FlattenForSB3

    env = FlattenForSB3(ltbench.make("ltbench/Relay-v0", control_hz=5))
    folder = tempfile.mkdtemp(prefix="ltbench-sb3-")
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    path = Path(folder) / "ppo_flat.zip"
    model = PPO("MlpPolicy", env, n_steps=128, batch_size=64, n_epochs=1, seed=0, device="cpu")
    model.learn(total_timesteps=256)
    model.save(path)
    env.close()
    return str(path)

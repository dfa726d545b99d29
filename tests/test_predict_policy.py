"""Wrapping a stable-baselines3 model (or anything with ``predict``) as a policy."""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from sb3_model import sb3_checkpoint, sb3_flat_checkpoint

import ltbench
from ltbench.core.errors import ConfigError
from ltbench.core.policy import PredictPolicy, batch_obs, make_policy
from ltbench.core.types import ACTION_DIM
from ltbench.evaluation.rollout import run_episodes

TASK = "ltbench/Relay-v0"


def test_a_saved_ppo_acts_as_its_own_predict_does() -> None:
    from stable_baselines3 import PPO

    env = ltbench.make(TASK)
    obs, _ = env.reset(seed=3)
    policy = make_policy("sb3", env, checkpoint=sb3_checkpoint(), seed=0)
    model = PPO.load(sb3_checkpoint(), device="cpu")
    keys = ("objects", "phase", "proprio")
    for _ in range(5):
        batch = batch_obs(obs)  # holds the instruction too, which PPO cannot read
        expected, _ = model.predict({k: batch[k] for k in keys}, deterministic=True)
        action = policy.act(batch)
        np.testing.assert_allclose(action, np.clip(expected, -1, 1), atol=1e-6)
        obs, *_ = env.step(action[0])
    assert policy.metadata.name == "sb3-PPO" and policy.metadata.parameter_count > 0
    env.close()


def test_the_sb3_policy_runs_episodes_through_the_runner() -> None:
    results = list(run_episodes(TASK, "sb3", seed=1_000_000, episodes=1, env_kwargs={
        "control_hz": 5}, policy_kwargs={"checkpoint": sb3_checkpoint()}))
    assert results[0].steps > 0 and results[0].policy == "sb3"


def test_a_ppo_trained_on_flatten_for_sb3_acts_as_on_the_wrapper() -> None:
    from stable_baselines3 import PPO

    from ltbench.core.wrappers import FlattenForSB3

    env = ltbench.make(TASK, control_hz=5)
    flat = FlattenForSB3(env)
    obs, _ = env.reset(seed=3)
    policy = make_policy("sb3", env, checkpoint=sb3_flat_checkpoint())
    model = PPO.load(sb3_flat_checkpoint(), device="cpu")
    for _ in range(5):
        expected, _ = model.predict(flat.observation(obs)[None], deterministic=True)
        action = policy.act(batch_obs(obs))
        np.testing.assert_allclose(action, np.clip(expected, -1, 1), atol=1e-6)
        obs, *_ = env.step(action[0])
    env.close()


def test_rollout_runs_an_sb3_model_file_and_refuses_a_bad_one(
        tmp_path: Any, capsys: pytest.CaptureFixture[str]) -> None:
    from ltbench.cli import main as cli

    base = ["rollout", "--task", "Relay-v0", "--policy", "sb3", "--control-hz", "5"]
    assert cli.main([*base, "--checkpoint", sb3_flat_checkpoint(), "--episodes", "2",
                     "--json"]) == 0
    assert len(capsys.readouterr().out.strip().splitlines()) == 2  # one JSON line an episode
    assert cli.main(["eval", "--task", "Relay-v0", "--checkpoint", sb3_flat_checkpoint(),
                     "--control-hz", "5", "--episodes", "1", "--num-envs", "1"]) == 0
    capsys.readouterr()
    for argv, message in (
            (base, "the sb3 policy needs a model: --checkpoint MODEL.zip"),
            ([*base, "--checkpoint", str(tmp_path / "none.zip")], "does not exist"),
            ([*base, "--checkpoint", sb3_flat_checkpoint(), "--obs-mode", "privileged"],
             "was it trained on another task or observation mode?")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    junk = tmp_path / "junk.zip"
    junk.write_bytes(b"not a zip")
    assert cli.main([*base, "--checkpoint", str(junk)]) == 2
    assert "cannot read" in capsys.readouterr().err


class Recurrent:
    """A predict-style model that counts steps since each episode start in its state."""

    observation_space = gym.spaces.Dict({"proprio": gym.spaces.Box(-5, 5, (2, 9))})

    def __init__(self) -> None:
        self.starts: list[list[bool]] = []

    def predict(self, obs: dict[str, Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = False) -> tuple[np.ndarray, Any]:
        assert set(obs) == {"proprio"}
        n = obs["proprio"].shape[0]
        self.starts.append(list(map(bool, episode_start)))
        count = np.zeros(n) if state is None else state
        count = np.where(episode_start, 0, count + 1)
        return np.repeat((count / 100.0)[:, None], ACTION_DIM, axis=1), count


def test_state_and_episode_starts_follow_resets() -> None:
    model = Recurrent()
    policy = PredictPolicy(model, 2)
    obs = {"proprio": np.zeros((2, 2, 9)), "instruction": ("a", "b")}
    counts = [policy.act(obs)[:, 0] * 100 for _ in range(3)]
    policy.reset(np.array([False, True]))
    counts.append(policy.act(obs)[:, 0] * 100)
    assert model.starts == [[True, True], [False, False], [False, False], [False, True]]
    np.testing.assert_allclose(counts, [[0, 0], [1, 1], [2, 2], [3, 0]], atol=1e-5)


def test_bad_models_and_outputs_are_refused() -> None:
    with pytest.raises(ConfigError, match="no predict method"):
        PredictPolicy(object(), 1)

    class Short(Recurrent):
        def predict(self, obs: dict[str, Any], state: Any = None, episode_start: Any = None,
                    deterministic: bool = False) -> tuple[np.ndarray, Any]:
            return np.zeros((1, 4)), None

    with pytest.raises(ConfigError, match="need \\(1, 16\\)"):
        PredictPolicy(Short(), 1).act({"proprio": np.zeros((1, 2, 9))})
    with pytest.raises(ConfigError, match="lacks"):
        PredictPolicy(Recurrent(), 1).act({"objects": np.zeros((1, 3, 8))})


def test_ppo_on_the_raw_env_says_to_use_the_wrapper() -> None:
    from stable_baselines3 import PPO

    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    assert env.observation_space["instruction"].shape is None  # to gymnasium, still Text's
    with pytest.raises(TypeError, match=r"wrap the env in ltbench\.core\.wrappers\.FlattenForSB3"):
        PPO("MultiInputPolicy", env, n_steps=64, batch_size=32, device="cpu")
    env.close()

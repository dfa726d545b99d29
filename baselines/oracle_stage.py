"""Oracle stage: the single-step model fed the privileged stage index.

The upper bound that memory could reach: it knows what a memoryless policy
cannot. It needs ``obs_mode="privileged"`` (it reads ``stage``, never
``hidden``). With the model option ``hidden_dim = -1`` it also reads the
task's hidden state (``hidden``, sized from the environment): on Circuit
in one-shot mode, where the stage says "place the first component" but not
which, that is the target configuration, the upper bound that needs no
memory at all (a sweep variant: ``model = { hidden_dim = -1 }``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ltbench.core.errors import ConfigError
from ltbench.learning.learned import LearnedPolicy, build_policy


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None,
         model: dict[str, Any] | None = None, **_: Any) -> LearnedPolicy:
    if env is not None:
        space = getattr(env, "single_observation_space", None) or env.observation_space
        if "stage" not in space.spaces:
            raise ConfigError("oracle_stage reads the stage index: use --obs-mode privileged")
    return build_policy("oracle_stage", env, seed=seed, checkpoint=checkpoint,
                        num_envs=num_envs, config={**(model or {}), "n_stages": -1})

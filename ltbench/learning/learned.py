"""Learned policies: a :class:`~ltbench.learning.model.PolicyModel` behind the policy interface.

:class:`LearnedPolicy` keeps, per environment, the model's temporal state
(fixed size), the frames the history model needs (``history_gap`` of them)
and a flag for the first step of an episode. It replans every step and
executes the first action of the chunk, so a temporal layer sees every
timestep, as in training. Checkpoints are directories holding
``model.safetensors`` and ``config.json``; never pickles.
"""

from __future__ import annotations

import json
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load_file, save_file

from ltbench.core.errors import ConfigError
from ltbench.core.policy import Policy
from ltbench.core.types import ActionBatch, BoolMask, ObsBatch, PolicyMetadata
from ltbench.learning.model import (
    COMMITS,
    DEFAULT_COMMIT,
    ModelConfig,
    PolicyModel,
    count_parameters,
    to_tensors,
)

INFERENCE_THREADS = 1
"""Torch intra-op threads while a learned policy acts. One step's batch is
small, so more threads only add synchronisation: 26 ms per act with one
thread against 533 ms with two, on this 2-core machine under load."""


@dataclass
class PolicySpec:
    """What a checkpoint records besides the weights."""

    name: str
    model: ModelConfig
    context_length: int = 1
    obs_mode: str = "state"
    control_hz: float = 30
    trained_on: str = ""
    preset: str = ""
    """The preset it was trained at ("": not recorded, or not trained)."""
    train_steps: int | None = None
    """Its optimiser steps (``None``: not recorded, or not trained)."""

    def to_json(self) -> str:
        d = {**self.__dict__, "model": self.model.to_dict()}
        return json.dumps(d, indent=2, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> PolicySpec:
        d = json.loads(text)
        d.pop("temporal_kwargs", None)  # recorded, always empty, by checkpoints before 0.1.1
        return cls(**{**d, "model": ModelConfig.from_dict(d["model"])})


def save_checkpoint(directory: str | Path, model: PolicyModel, spec: PolicySpec) -> Path:
    path = Path(directory)
    path.mkdir(parents=True, exist_ok=True)
    save_file({k: v.contiguous() for k, v in model.state_dict().items()},
              str(path / "model.safetensors"))
    (path / "config.json").write_text(spec.to_json())
    return path


def read_spec(directory: str | Path) -> PolicySpec:
    """A checkpoint's record (policy name, model config, ...) without its weights."""
    path = Path(directory)
    if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
        raise ConfigError(f"{path} is not a checkpoint (needs config.json and model.safetensors)")
    return PolicySpec.from_json((path / "config.json").read_text())


def load_checkpoint(directory: str | Path, temporal_factory: Any = None) -> tuple[
    PolicyModel, PolicySpec
]:
    path = Path(directory)
    spec = read_spec(path)
    model = PolicyModel(spec.model, temporal_factory)
    model.load_state_dict(load_file(str(path / "model.safetensors")))
    return model.eval(), spec


class LearnedPolicy(Policy):
    """A trained (or freshly initialised) model driving ``num_envs`` environments."""

    def __init__(self, model: PolicyModel, spec: PolicySpec, num_envs: int,
                 seed: int | None = None, commit: str = DEFAULT_COMMIT,
                 threads: int | None = INFERENCE_THREADS) -> None:
        super().__init__(num_envs)
        if threads is not None:
            torch.set_num_threads(threads)
        if commit not in COMMITS:
            raise ConfigError(f"commit must be one of {COMMITS}, got {commit!r}")
        self.model, self.spec, self.commit = model.eval(), spec, commit
        self.context_length = spec.context_length
        self.metadata = PolicyMetadata(name=spec.name, parameter_count=count_parameters(model),
                                       trained_on=spec.trained_on)
        gap = spec.model.history_gap
        self._frames: list[deque[dict[str, Any]]] = [deque(maxlen=gap + 1)
                                                     for _ in range(num_envs)]
        self._gens = [torch.Generator() for _ in range(num_envs)]
        root = np.random.SeedSequence(seed)
        for g, s in zip(self._gens, root.generate_state(num_envs), strict=True):
            g.manual_seed(int(s))
        self.states = model.initial_state(num_envs)
        self._fresh = np.ones(num_envs, dtype=bool)

    def _reset(self, mask: BoolMask, seeds: Sequence[int | None] | None) -> None:
        init = self.model.initial_state(self.num_envs)
        for i in map(int, np.flatnonzero(mask)):
            self._frames[i].clear()
            self._fresh[i] = True
            seed = None if seeds is None else seeds[i]
            if seed is not None:
                self._gens[i].manual_seed(int(seed) & 0xFFFF_FFFF)
        m = torch.as_tensor(mask)
        self.states = [_select_state(m, a, b) for a, b in zip(init, self.states, strict=True)]

    def act(self, obs: ObsBatch) -> ActionBatch:
        return np.clip(self.act_chunk(obs)[:, 0], -1.0, 1.0).astype(np.float32)

    def act_chunk(self, obs: ObsBatch) -> np.ndarray:
        """This step's whole sampled action chunk, (num_envs, H, 16), unclipped;
        advances the policy's state exactly as :meth:`act` does."""
        gap = self.spec.model.history_gap
        keys = [k for k in obs if k != "hidden" or self.spec.model.hidden_dim]
        frames = []
        for i in range(self.num_envs):
            frame = {k: obs[k][i] for k in keys}
            self._frames[i].append(frame)
            frames.append([self._frames[i][0], frame] if gap else [frame])
        t = len(frames[0])
        seq = {k: (np.stack([[f[k] for f in fs] for fs in frames]) if k != "instruction"
                   else [[f[k] for f in fs] for fs in frames]) for k in keys}
        tensors = to_tensors(seq, self.spec.model.instruction_buckets)
        start = np.zeros((self.num_envs, t), dtype=bool)
        start[:, 0] = True
        start[:, -1] = self._fresh
        # Each environment draws its own noise, so batching never mixes them;
        # the noise commit draws a second chunk of it.
        h = self.spec.model.chunk
        draws = 2 if self.model.has_temporal and self.commit == "noise" else 1
        noise = torch.stack([torch.randn(draws, h, 16, generator=g) for g in self._gens])
        chunk, self.states = self.model.sample(
            tensors, self.states, torch.as_tensor(start), commit=self.commit,
            noise=noise[:, 0], commit_noise=noise[:, 1] if draws == 2 else None)
        self._fresh[:] = False
        return chunk.numpy()


def _select_state(mask: torch.Tensor, init: Any, current: Any) -> Any:
    """Per environment, the initial state where ``mask`` is set, else the current one."""
    if current is None:
        return None
    if isinstance(current, torch.Tensor):
        m = mask.reshape(-1, *([1] * (current.dim() - 1)))
        return torch.where(m, init, current)
    if isinstance(current, list | tuple):
        return type(current)(_select_state(mask, a, b) for a, b in zip(init, current,
                                                                       strict=True))
    if isinstance(current, dict):
        return {k: _select_state(mask, init[k], current[k]) for k in current}
    raise TypeError(f"unsupported temporal state type {type(current).__name__}")


def env_shapes(env: Any) -> dict[str, Any]:
    """What a model needs to know of an environment: object count, stages, cameras."""
    space = getattr(env, "single_observation_space", None) or env.observation_space
    spaces = space.spaces
    base = env.unwrapped if hasattr(env, "unwrapped") and not hasattr(env, "num_envs") else None
    if base is None and hasattr(env, "envs"):
        base = env.envs[0].unwrapped
    return {
        "n_objects": spaces["objects"].shape[0] if "objects" in spaces else 0,
        "n_stages": len(base.stage_names) if base is not None else 0,
        "hidden_dim": spaces["hidden"].shape[0] if "hidden" in spaces else 0,
        "cameras": tuple(k[4:] for k in spaces if k.startswith("rgb_")),
        "control_hz": float(getattr(base, "control_hz", 30)),
        "obs_mode": getattr(base, "obs_mode", "state"),
        "task_id": getattr(base, "task_id", None),
    }


def check_fits(spec: PolicySpec, env: Any, where: str) -> None:
    """Refuse a checkpoint whose observation shapes are not the task's (a Relay
    policy on Gear Bot), with a clear message instead of a shape error
    deep in the model."""
    shapes = env_shapes(env)
    task = shapes["task_id"] or "this task"
    if spec.model.n_objects != shapes["n_objects"]:
        raise ConfigError(f"checkpoint {where} reads {spec.model.n_objects} object rows "
                          f"(trained on {spec.trained_on or 'another task'}); {task} has "
                          f"{shapes['n_objects']}")
    if spec.model.hidden_dim and spec.model.hidden_dim != shapes["hidden_dim"]:
        raise ConfigError(f"checkpoint {where} reads a hidden state of {spec.model.hidden_dim} "
                          f"values; {task} here gives {shapes['hidden_dim'] or 'none'} (the "
                          "hidden state is observed in obs_mode privileged)")
    if tuple(spec.model.cameras) != tuple(shapes["cameras"]):
        raise ConfigError(f"checkpoint {where} reads cameras {list(spec.model.cameras)}; "
                          f"{task} here gives {list(shapes['cameras'])}")


def build_policy(name: str, env: Any, *, seed: int | None, checkpoint: str | Path | None,
                 num_envs: int | None, config: dict[str, Any], temporal_factory: Any = None,
                 context_length: int = 1, commit: str = DEFAULT_COMMIT,
                 init_seed: int = 0) -> LearnedPolicy:
    """A learned policy from a checkpoint, or freshly initialised from ``config``
    and the environment's shapes when there is none (weights from
    ``init_seed``, so that ``seed``, like a checkpoint's, only seeds the
    sampling noise)."""
    n = num_envs or int(getattr(env, "num_envs", 1))
    if checkpoint is not None:
        model, spec = load_checkpoint(checkpoint, temporal_factory)
        if spec.name != name:
            raise ConfigError(f"checkpoint {checkpoint} holds policy {spec.name!r}, not {name!r}")
        if env is not None:
            check_fits(spec, env, str(checkpoint))
        return LearnedPolicy(model, spec, n, seed=seed, commit=commit)
    shapes = env_shapes(env) if env is not None else {}
    cfg_kwargs: dict[str, Any] = {k: shapes[k] for k in ("n_objects", "cameras") if k in shapes}
    cfg_kwargs.update(config)
    if cfg_kwargs.get("n_stages") == -1:  # "the environment's stage count"
        cfg_kwargs["n_stages"] = shapes.get("n_stages", 0)
    if cfg_kwargs.get("hidden_dim") == -1:  # "the environment's hidden-state size"
        if not shapes.get("hidden_dim"):
            raise ConfigError(f"{name} with hidden_dim -1 reads the privileged hidden state: "
                              "use --obs-mode privileged")
        cfg_kwargs["hidden_dim"] = shapes["hidden_dim"]
    cfg = ModelConfig(**cfg_kwargs)
    torch.manual_seed(init_seed)
    model = PolicyModel(cfg, temporal_factory)
    spec = PolicySpec(name=name, model=cfg, context_length=context_length,
                      obs_mode=shapes.get("obs_mode", "state"),
                      control_hz=shapes.get("control_hz", 30), trained_on="untrained")
    return LearnedPolicy(model, spec, n, seed=seed, commit=commit)

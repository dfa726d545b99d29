"""RoboTTT as an ltbench policy: the shared DiT head with a TTT layer in every block.

``make`` is the ``ltbench.policies`` entry point (``robottt``). It builds a
:class:`ltbench.learned.LearnedPolicy` whose blocks each carry a
:class:`robottt.ttt.TTTLayer`, 16 register tokens by default (a ``model``
override sets another count: the ``tiny`` preset passes 4), context length
64 unless told, and the commit rule of :meth:`ltbench.model.PolicyModel.sample`
(:data:`ltbench.model.COMMITS`: ``"noise"``, the default, commits from one
more pass over fresh noise at tau = 0; ``"clean"``, from one more pass over
the final chunk at tau = 0.999; ``"last"``, from the last denoising pass).

Decisions fixed here:

- The layer's options travel in ``ModelConfig.temporal`` (``"ttt-mlp-all"``,
  ``"ttt-linear-state+action"``, ...), which the checkpoint's
  ``config.json`` records, so the module-level :func:`robottt.ttt.ttt_factory`
  rebuilds the same layer from ``load_checkpoint`` alone;
  ``PolicySpec.temporal_kwargs`` stays unused, since ``build_policy`` does not
  thread it to the factory.
- ``fast_model`` and ``tokens`` default to ``None``: ``"mlp"`` and ``"all"``
  for a fresh policy, the checkpoint's own when loading one (naming a
  different value than the checkpoint holds is a :class:`ConfigError`).
- ``init`` names a trained ``single_step`` checkpoint to start from
  (:func:`init_from_single_step`): everything but the temporal layers and
  their gates is copied, and must match exactly (same config, registers
  included). With the gates at zero the policy then acts as the
  single-step model did; at their init (``tanh(0.001)``) nearly so.

Measurement helpers (not tests): :func:`training_memory` and
:func:`peak_training_memory` (peak resident memory of one training batch,
each case in a fresh process) sit beside :func:`robottt.ttt.step_latency`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file

from ltbench.errors import ConfigError
from ltbench.learned import LearnedPolicy, PolicySpec, build_policy
from ltbench.model import DEFAULT_COMMIT, ModelConfig, PolicyModel
from robottt.ttt import parse_temporal, temporal_name, ttt_factory

NAME = "robottt"
DEFAULT_REGISTERS = 16
DEFAULT_CONTEXT = 64
SOURCE_POLICY = "single_step"


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None, model: dict[str, Any] | None = None,
         context_length: int = DEFAULT_CONTEXT, commit: str = DEFAULT_COMMIT,
         fast_model: str | None = None, tokens: str | None = None,
         init: str | Path | None = None, **_: Any) -> LearnedPolicy:
    """A RoboTTT policy: from ``checkpoint``, else fresh (from ``init``, a
    single_step checkpoint, when given)."""
    if context_length < 1:
        raise ConfigError(f"Got {context_length} for `context_length`; need >= 1")
    if checkpoint is not None:
        if init is not None:
            raise ConfigError("give `checkpoint` (a robottt checkpoint) or `init` (a "
                              "single_step one to start from), not both")
        policy = build_policy(NAME, env, seed=seed, checkpoint=checkpoint, num_envs=num_envs,
                              config={}, temporal_factory=ttt_factory, commit=commit)
        held = parse_temporal(policy.spec.model.temporal)
        for field_name, asked, have in zip(("fast_model", "tokens"), (fast_model, tokens), held,
                                           strict=True):
            if asked is not None and asked != have:
                raise ConfigError(f"Got {asked!r} for `{field_name}` but checkpoint "
                                  f"{checkpoint} holds {have!r}")
        return policy
    overrides = dict(model or {})
    name = temporal_name(fast_model or "mlp", tokens or "all")
    if "temporal" in overrides and overrides["temporal"] != name:
        if fast_model is not None or tokens is not None:
            raise ConfigError(f"Got {overrides['temporal']!r} for `model.temporal` and "
                              f"{name!r} from `fast_model`/`tokens`; give one of them")
        parse_temporal(overrides["temporal"])
        name = overrides["temporal"]
    config = {"registers": DEFAULT_REGISTERS, **overrides, "temporal": name}
    policy = build_policy(NAME, env, seed=seed, checkpoint=None, num_envs=num_envs,
                          config=config, temporal_factory=ttt_factory,
                          context_length=context_length, commit=commit)
    if init is not None:
        init_from_single_step(policy.model, init)
        policy.spec.trained_on = f"untrained; initialised from {SOURCE_POLICY} {init}"
        policy.states = policy.model.initial_state(policy.num_envs)
    return policy


def _is_new(key: str) -> bool:
    """A parameter RoboTTT adds to the single-step model: temporal layers, gates."""
    parts = key.split(".")
    return "temporal" in parts or parts[-1] == "alpha"


def init_from_single_step(model: PolicyModel, checkpoint_dir: str | Path) -> list[str]:
    """Load a trained single_step checkpoint into a RoboTTT ``model``, in place.

    Every parameter the two share is copied; the checkpoint's config must
    equal the model's in every field but ``temporal`` (so the register count
    too). Returns the names left at their initialisation (the temporal
    layers and their gates).
    """
    path = Path(checkpoint_dir)
    if not (path / "config.json").exists() or not (path / "model.safetensors").exists():
        raise ConfigError(f"{path} is not a checkpoint (needs config.json and model.safetensors)")
    spec = PolicySpec.from_json((path / "config.json").read_text())
    if spec.name != SOURCE_POLICY or spec.model.temporal != "none":
        raise ConfigError(f"checkpoint {path} holds policy {spec.name!r} (temporal "
                          f"{spec.model.temporal!r}); init needs a {SOURCE_POLICY!r} one")
    mismatched = [
        f"{f.name}={getattr(spec.model, f.name)!r} in the checkpoint and "
        f"{getattr(model.cfg, f.name)!r} here"
        for f in fields(ModelConfig)
        if f.name != "temporal" and getattr(spec.model, f.name) != getattr(model.cfg, f.name)
    ]
    if mismatched:
        raise ConfigError(f"cannot initialise from {path}: Got " + "; ".join(mismatched)
                          + "; need the same model config")
    weights = load_file(str(path / "model.safetensors"))
    own = model.state_dict()
    problems = [f"{k} is not in the RoboTTT model" for k in weights if k not in own]
    problems += [f"{k} has shape {tuple(v.shape)} in the checkpoint and "
                 f"{tuple(own[k].shape)} here" for k, v in weights.items()
                 if k in own and v.shape != own[k].shape]
    problems += [f"{k} is missing from the checkpoint" for k in own
                 if k not in weights and not _is_new(k)]
    if problems:
        raise ConfigError(f"cannot initialise from {path}: " + "; ".join(problems))
    result = model.load_state_dict(weights, strict=False)
    assert not result.unexpected_keys, result.unexpected_keys
    return list(result.missing_keys)


# -------------------------------------------------------------- measuring
WARMUP_STEPS = 40
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}
"""glibc settings for the measuring process: large blocks are mapped and
freed memory is returned at once, so that resident memory follows the live
allocations instead of the allocator's cache."""
TINY = {"d_model": 64, "n_blocks": 2, "chunk": 4, "registers": 4}


def fake_batch(cfg: ModelConfig, b: int, t: int, seed: int) -> dict[str, Any]:
    """Random training tensors of ``b`` sequences of ``t`` timesteps, shaped as
    :func:`ltbench.train.batch_tensors` makes them for ``cfg``."""
    g = torch.Generator().manual_seed(seed)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    obs = {
        "proprio": torch.randn(b, t, cfg.n_arms, cfg.proprio_dim, generator=g),
        "objects": torch.randn(b, t, cfg.n_objects, cfg.object_dim, generator=g),
        "phase": torch.zeros(b, t, dtype=torch.long),
        "instruction": torch.zeros(b, t, cfg.instruction_buckets),
    }
    if cfg.n_stages:
        obs["stage"] = torch.zeros(b, t, dtype=torch.long)
    return {"obs": obs, "actions": torch.randn(b, t, cfg.chunk, 16, generator=g),
            "action_mask": torch.ones(b, t, cfg.chunk, dtype=torch.bool),
            "loss_mask": torch.ones(b, t, dtype=torch.bool), "episode_start": start}


def _rss_kib(field_name: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field_name} (needs Linux)")


def training_memory(context: int, segment: int, batch: int = 2,
                    model: dict[str, Any] | None = None, seed: int = 0,
                    policy: str = NAME) -> dict[str, Any]:
    """Peak resident memory of one training batch of ``context`` timesteps.

    MiB above the level before the step (after a short warm-up step): the
    loss and its backward with truncated BPTT over ``segment`` timesteps
    (0: full BPTT), on random tensors shaped as the loader's. Linux only (it
    resets and reads the process's peak RSS); run it in a fresh process, as
    :func:`peak_training_memory` does. ``policy`` names another registered
    sequence policy to measure the same way (its ``make`` at the same sizes;
    a KV cache is sized to hold ``context``)."""
    from ltbench.train import TrainConfig, sequence_loss

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    if policy == NAME:
        cfg = ModelConfig(**{**TINY, **(model or {}), "temporal": temporal_name()})
        net = PolicyModel(cfg, ttt_factory).train()
    else:
        from ltbench.policy import make_policy

        learned = make_policy(policy, None, model={**TINY, **(model or {})}, max_context=context)
        assert isinstance(learned, LearnedPolicy)
        net, cfg = learned.model.train(), learned.model.cfg
    data = fake_batch(cfg, batch, context, seed)
    train_cfg = TrainConfig(segment=segment)
    # a warm-up step (checkpointed groups included), so that first-call
    # allocations are not counted as the step's
    warm = fake_batch(cfg, batch, WARMUP_STEPS, seed + 1)
    sequence_loss(net, warm, train_cfg, torch.Generator().manual_seed(seed))
    net.zero_grad(set_to_none=True)
    del warm
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to now
    base = _rss_kib("VmRSS")
    sequence_loss(net, data, train_cfg, torch.Generator().manual_seed(seed))
    peak = _rss_kib("VmHWM")
    return {"context": context, "segment": segment, "batch": batch, "policy": policy,
            "peak_mib": (peak - base) / 1024.0, "model": {**TINY, **(model or {})}}


def peak_training_memory(cases: Sequence[tuple[int, int]] = ((1024, 64), (8192, 64),
                                                             (1024, 0), (2048, 0)),
                         batch: int = 2, model: dict[str, Any] | None = None,
                         policy: str = NAME) -> list[dict[str, Any]]:
    """:func:`training_memory` for each ``(context, segment)``, each in a
    fresh Python process (with :data:`MALLOC_ENV`) so that no allocator
    cache carries over."""
    out = []
    for context, segment in cases:
        code = ("import json, sys; from robottt.policy import training_memory; "
                "print(json.dumps(training_memory(*json.loads(sys.argv[1]))))")
        args = json.dumps([context, segment, batch, model, 0, policy])
        res = subprocess.run([sys.executable, "-c", code, args], capture_output=True, text=True,
                             check=True, env={**os.environ, **MALLOC_ENV})
        out.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out

"""RoboTTT as an ltbench policy: the shared DiT head with a TTT layer in every block.

``make`` is the ``ltbench.policies`` entry point (``robottt``). It builds a
:class:`ltbench.learning.learned.LearnedPolicy` whose blocks each carry a
:class:`ltbench.robottt.ttt.TTTLayer`, 16 register tokens by default (a ``model``
override sets another count: the ``tiny`` preset passes 4), context length
64 unless told, and the commit rule of :meth:`ltbench.learning.model.PolicyModel.sample`
(:data:`ltbench.core.types.COMMITS`: ``"noise"``, the default, commits from one
more pass over fresh noise at tau = 0; ``"clean"``, from one more pass over
the final chunk at tau = 0.999; ``"last"``, from the last denoising pass).

Decisions fixed here:

- The layer's options travel in ``ModelConfig.temporal`` (``"ttt-mlp-all"``,
  ``"ttt-linear-state+action"``, ...), which the checkpoint's
  ``config.json`` records, so the module-level :func:`ltbench.robottt.ttt.ttt_factory`
  rebuilds the same layer from ``load_checkpoint`` alone.
- ``fast_model`` and ``tokens`` default to ``None``: ``"mlp"`` and ``"all"``
  for a fresh policy, the checkpoint's own when loading one (naming a
  different value than the checkpoint holds is a :class:`ConfigError`).
- ``init`` names a trained ``single_step`` checkpoint to start from
  (:func:`init_from_single_step`): everything but the temporal layers and
  their gates is copied, and must match exactly (same config, registers
  included). With the gates at zero the policy then acts as the
  single-step model did; at their init (``tanh(0.001)``) nearly so.

Its latency and training memory are measured by ltbench's own harnesses,
which serve every temporal layer alike (:mod:`ltbench.bench.policy`,
:mod:`ltbench.bench.memory`).
"""

from __future__ import annotations

from dataclasses import fields
from pathlib import Path
from typing import Any

from safetensors.torch import load_file

from ltbench.core.errors import ConfigError
from ltbench.learning.learned import LearnedPolicy, PolicySpec, build_policy
from ltbench.learning.model import DEFAULT_COMMIT, ModelConfig, PolicyModel
from ltbench.robottt.ttt import parse_temporal, temporal_name, ttt_factory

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


# ------------------------------------------------------------ benchmarks
def bench_fast_paths(repeats: int) -> dict[str, Any]:
    """``ltbench bench train``'s figure for RoboTTT (:func:`ltbench.core.registry.policy_hook`):
    the analytic inner gradient against autograd."""
    from ltbench.robottt.ttt import inner_update_speed

    return {"inner_gradient": inner_update_speed(repeats=max(10, 10 * repeats))}

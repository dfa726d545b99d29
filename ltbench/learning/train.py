"""The trainer every learned policy shares (DESIGN 6, the paper's Sec. 3.2).

One loop, whatever the temporal layer: sequence batches from
:class:`ltbench.learning.loader.SequenceLoader`; the per-timestep flow-matching loss
averaged over the sequence under its masks; sequence action forcing (or the
shared-noise ablation); truncated BPTT, in which the temporal state is
carried across segment boundaries and detached there; freezing all but the
temporal layers and registers for pretraining; AdamW with a cosine or
warmup-stable-decay schedule; gradient clipping; safetensors checkpoints
that resume; a progress bar.

Data parallel under ``torchrun`` (DDP). Started as ::

    torchrun --nproc_per_node 2 -m ltbench.cli.main train --policy single_step \
        --task Relay-v0 --preset tiny --out runs/relay

each process is one rank of a gloo process group (:mod:`ltbench.learning.distributed`
joins it from torchrun's ``RANK``/``WORLD_SIZE``/``MASTER_*`` variables;
:func:`train` does so itself when the caller has not). :func:`train` then
wraps the model in :class:`~torch.nn.parallel.DistributedDataParallel`
through :class:`LossModule` (DDP wraps ``forward``; the model's loss is the
method :meth:`PolicyModel.loss`), which broadcasts rank 0's weights and
buffers (the normalisation statistics) at the start and averages the
gradients of every step, so all ranks take the same optimiser steps and
end with identical weights. Each rank should draw different batches: the
caller seeds its loader with ``seed + rank`` (as
:func:`ltbench.learning.pipeline.train_policy` does), and the flow noise of rank
``r`` comes from its own stream. A truncated-BPTT step runs every segment's
backward without synchronising (``no_sync``) and reduces once, on the
last. Only rank 0 shows the progress bar and writes the checkpoint; the
other ranks wait for it. The losses returned (and saved) are the means
over ranks. The effective batch is ``world_size`` times the loader's; the
learning rate is not rescaled.
"""

from __future__ import annotations

import contextlib
import itertools
import json
import math
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors.torch import load_file, save_file
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from ltbench.core.errors import ConfigError
from ltbench.learning import distributed
from ltbench.learning.learned import PolicySpec, save_checkpoint
from ltbench.learning.model import PolicyModel, to_tensors

SCHEDULES = ("cosine", "wsd", "constant")
TRAINABLE = ("all", "temporal")


@dataclass(frozen=True)
class TrainConfig:
    """How to train; checked on construction."""

    steps: int = 500
    lr: float = 3e-4
    weight_decay: float = 1e-5
    schedule: str = "cosine"
    warmup: int = 20
    grad_clip: float = 1.0
    segment: int = 0
    """Truncated-BPTT segment length in timesteps (0: the whole sequence)."""
    shared_tau: bool = False
    """The ablation: one flow timestep per sequence instead of per chunk."""
    trainable: str = "all"
    """``"temporal"`` trains only the temporal layers, their gates and the registers."""
    seed: int = 0
    log_every: int = 10

    def __post_init__(self) -> None:
        if self.schedule not in SCHEDULES:
            raise ConfigError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if self.trainable not in TRAINABLE:
            raise ConfigError(f"trainable must be one of {TRAINABLE}, got {self.trainable!r}")
        if self.steps < 1 or self.segment < 0 or self.warmup < 0:
            raise ConfigError(
                f"need steps >= 1, segment >= 0, warmup >= 0; got steps={self.steps}, "
                f"segment={self.segment}, warmup={self.warmup}"
            )


def learning_rate(step: int, cfg: TrainConfig) -> float:
    """The schedule's learning rate at ``step`` (0-based)."""
    if step < cfg.warmup:
        return cfg.lr * (step + 1) / cfg.warmup
    if cfg.schedule == "constant":
        return cfg.lr
    progress = (step - cfg.warmup) / max(1, cfg.steps - cfg.warmup)
    if cfg.schedule == "cosine":
        return cfg.lr * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))
    decay_from = 0.8  # warmup-stable-decay: the last 20% decays linearly to zero
    return cfg.lr if progress < decay_from else cfg.lr * (1 - progress) / (1 - decay_from)


def set_trainable(model: PolicyModel, which: str) -> list[torch.nn.Parameter]:
    """Freeze all but ``which``; returns the parameters left trainable."""
    for name, p in model.named_parameters():
        p.requires_grad = which == "all" or name == "registers" or any(
            part in name.split(".") for part in ("temporal", "alpha")
        )
    return [p for p in model.parameters() if p.requires_grad]


def batch_tensors(batch: Any, model: PolicyModel, device: str = "cpu") -> dict[str, Any]:
    """A loader batch as the model's tensors (observations, targets, masks)."""
    obs = {k: v for k, v in batch.obs.items() if k != "hidden" or model.cfg.hidden_dim}
    return {
        "obs": to_tensors(obs, model.cfg.instruction_buckets, device),
        "actions": torch.as_tensor(batch.actions, device=device).float(),
        "action_mask": torch.as_tensor(batch.action_mask, device=device),
        "loss_mask": torch.as_tensor(batch.loss_mask & batch.valid, device=device),
        "episode_start": torch.as_tensor(batch.episode_start, device=device),
        "start_step": (None if getattr(batch, "start_step", None) is None
                       else torch.as_tensor(batch.start_step, device=device)),
    }


def starting_state(model: PolicyModel, t: dict[str, Any]) -> tuple[Any, Any]:
    """The temporal state and episode-start mask a batch's first segment begins with.

    A sequence cut from the middle of an episode starts from the layers'
    initial state (the TTT layer's ``W0``) at its true ``start_step``, so a
    layer that counts timesteps since the episode's start (the TTT layer's
    RoPE index) counts as it will at inference
    (:class:`ltbench.learning.model.TemporalLayer`); its first step then does not
    reset that count. Without ``start_step``: a fresh state (``None``) and
    the batch's own mask."""
    first = t.get("start_step")
    if first is None or not bool((first > 0).any()):
        return None, t["episode_start"]
    states = model.initial_state(int(first.shape[0]), start_step=first)
    episode_start = t["episode_start"].clone()
    episode_start[:, 0] &= first == 0
    return states, episode_start


class LossModule(torch.nn.Module):
    """The model with :meth:`PolicyModel.loss` as its ``forward``, for DDP to wrap."""

    def __init__(self, model: PolicyModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, *args: Any, **kwargs: Any) -> tuple[torch.Tensor, list[Any]]:
        return self.model.loss(*args, **kwargs)


def sequence_loss(model: PolicyModel, t: dict[str, Any], cfg: TrainConfig,
                  generator: torch.Generator | None = None, backward: bool = True,
                  ddp: DistributedDataParallel | None = None) -> float:
    """The loss of one batch, with truncated BPTT over segments.

    Each segment's loss is weighted by its share of the batch's loss-bearing
    timesteps, so the result equals the whole-sequence loss; the temporal
    state carries into the next segment, detached. With ``ddp`` (the model
    wrapped in a :class:`LossModule`) the gradients are averaged over ranks
    once, in the last segment's backward; every segment runs its backward,
    even one without loss-bearing steps, so the ranks' reductions pair up.
    """
    total_t = t["actions"].shape[1]
    seg = cfg.segment or total_t
    weight_all = t["loss_mask"].float().sum().clamp(min=1.0)
    loss_fn = ddp if ddp is not None else model.loss
    states, episode_start = starting_state(model, t)
    total = 0.0
    for s0 in range(0, total_t, seg):
        sl = slice(s0, s0 + seg)
        last = s0 + seg >= total_t
        obs = {k: v[:, sl] for k, v in t["obs"].items()}
        sync = ddp.no_sync() if ddp is not None and not last else contextlib.nullcontext()
        with sync:
            loss, states = loss_fn(obs, t["actions"][:, sl], t["action_mask"][:, sl],
                                   t["loss_mask"][:, sl], episode_start[:, sl], states,
                                   shared_tau=cfg.shared_tau, generator=generator)
            w = t["loss_mask"][:, sl].float().sum() / weight_all
            if backward and (w > 0 or ddp is not None):
                (loss * w).backward()
        total += float(loss.detach() * w)
        states = detach_state(states)
    return total


def detach_state(state: Any) -> Any:
    if state is None:
        return None
    if isinstance(state, torch.Tensor):
        return state.detach()
    if isinstance(state, list | tuple):
        return type(state)(detach_state(s) for s in state)
    if isinstance(state, dict):
        return {k: detach_state(v) for k, v in state.items()}
    raise TypeError(f"unsupported temporal state type {type(state).__name__}")


RANK_STREAM = 1_000_003
"""Rank ``r``'s flow-noise stream starts at ``seed + step + r * RANK_STREAM``."""


def train(model: PolicyModel, batches: Iterator[Any], cfg: TrainConfig, spec: PolicySpec,
          out: str | Path | None = None, progress: bool = True) -> list[float]:
    """Train ``model`` for ``cfg.steps`` batches; checkpoint into ``out``
    (resuming from it when it holds an unfinished run). Returns the losses.

    Under ``torchrun`` this is one rank of a data-parallel run (see the
    module docstring); ``out`` must then be a directory every rank sees.
    """
    distributed.init_from_env()
    rank = distributed.rank()
    torch.manual_seed(cfg.seed)
    params = set_trainable(model, cfg.trainable)
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    start = 0
    losses: list[float] = []
    if out is not None and (Path(out) / "train_state.json").exists():
        start, losses = _resume(Path(out), model, opt)
    start = distributed.same_on_all_ranks(start, "the step to resume from")
    model.train()
    ddp = None
    if distributed.is_distributed() and start < cfg.steps:
        first = next(batches)
        batches = itertools.chain([first], batches)
        unused = leaves_parameters_unused(model, batch_tensors(first, model), cfg, params)
        ddp = DistributedDataParallel(LossModule(model), find_unused_parameters=unused)
    gen = torch.Generator().manual_seed(cfg.seed + start + rank * RANK_STREAM)
    bar = tqdm(range(start, cfg.steps), desc=f"train {spec.name}",
               disable=not progress or rank != 0, leave=False)
    t0 = time.perf_counter()
    for step in bar:
        for group in opt.param_groups:
            group["lr"] = learning_rate(step, cfg)
        opt.zero_grad(set_to_none=True)
        loss = sequence_loss(model, batch_tensors(next(batches), model), cfg, gen, ddp=ddp)
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        losses.append(distributed.mean_over_ranks(loss))
        if step % cfg.log_every == 0:
            bar.set_postfix(loss=f"{losses[-1]:.4f}")
    model.eval()
    if out is not None and rank == 0:
        save_training(Path(out), model, spec, opt, cfg, losses, time.perf_counter() - t0)
    distributed.barrier()
    return losses


def leaves_parameters_unused(model: PolicyModel, t: dict[str, Any], cfg: TrainConfig,
                             params: list[torch.nn.Parameter]) -> bool:
    """Whether the loss of a batch's first segment leaves a trainable parameter
    without a gradient (the object encoder of a model without objects): DDP
    must then look for unused parameters every step, and only then.

    Reads gradients with :func:`torch.autograd.grad` and draws its noise from
    its own stream, so the training run itself is untouched.
    """
    seg = cfg.segment or t["actions"].shape[1]
    sl = slice(0, seg)
    loss, _ = model.loss({k: v[:, sl] for k, v in t["obs"].items()}, t["actions"][:, sl],
                         t["action_mask"][:, sl], t["loss_mask"][:, sl],
                         t["episode_start"][:, sl], shared_tau=cfg.shared_tau,
                         generator=torch.Generator().manual_seed(0))
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return any(g is None for g in grads)


def save_training(out: Path, model: PolicyModel, spec: PolicySpec, opt: torch.optim.Optimizer,
                  cfg: TrainConfig, losses: list[float], wall_s: float) -> None:
    save_checkpoint(out, model, spec)
    flat: dict[str, torch.Tensor] = {}
    for i, state in opt.state_dict()["state"].items():
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                flat[f"{i}.{k}"] = v.contiguous()
    save_file(flat, str(out / "optimizer.safetensors"))
    (out / "train_state.json").write_text(json.dumps(
        {"step": len(losses), "losses": losses, "config": asdict(cfg), "wall_s": wall_s},
        indent=1))


def _resume(out: Path, model: PolicyModel, opt: torch.optim.Optimizer) -> tuple[int, list[float]]:
    state = json.loads((out / "train_state.json").read_text())
    model.load_state_dict(load_file(str(out / "model.safetensors")))
    flat = load_file(str(out / "optimizer.safetensors"))
    sd = opt.state_dict()
    for key, value in flat.items():
        i, name = key.split(".", 1)
        sd["state"].setdefault(int(i), {})[name] = value
    opt.load_state_dict(sd)
    return int(state["step"]), list(state["losses"])

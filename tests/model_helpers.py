"""What the model tests share: fake observations, and the check that a
policy model's loss reaches every parameter of its temporal layers."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from ltbench.learning.model import ModelConfig, PolicyModel


def fake_obs(b: int, t: int, cfg: ModelConfig, seed: int = 0) -> dict[str, torch.Tensor]:
    """Random observations (B, T, ...) of two arms and ``cfg.n_objects`` objects."""
    g = torch.Generator().manual_seed(seed)
    return {
        "proprio": torch.randn(b, t, 2, 9, generator=g),
        "objects": torch.randn(b, t, cfg.n_objects, 8, generator=g),
        "phase": torch.zeros(b, t, dtype=torch.long),
        "instruction": torch.zeros(b, t, cfg.instruction_buckets),
    }


def loss_reaches_every_temporal_parameter(cfg: ModelConfig, factory: Callable[..., Any],
                                          b: int = 2, t: int = 6) -> list[Any]:
    """Backpropagate one loss over two sequences (the second with an episode
    start at step 3); assert that every temporal-layer parameter got a
    non-zero gradient; return the states after the last step."""
    torch.manual_seed(0)
    model = PolicyModel(cfg, factory)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    start[1, 3] = True
    loss, states = model.loss(fake_obs(b, t, cfg), torch.randn(b, t, cfg.chunk, 16),
                              torch.ones(b, t, cfg.chunk, dtype=torch.bool),
                              torch.ones(b, t, dtype=torch.bool), start)
    loss.backward()
    for block in model.blocks:
        assert block.temporal is not None
        for name, p in block.temporal.named_parameters():
            assert p.grad is not None and p.grad.abs().max() > 0, name
    return states

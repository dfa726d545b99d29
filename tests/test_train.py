"""The trainer: truncated BPTT, freezing, schedules, checkpoints that resume."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from ltbench.core.errors import ConfigError
from ltbench.learning.learned import PolicySpec, load_checkpoint
from ltbench.learning.model import ModelConfig, PolicyModel
from ltbench.learning.train import TrainConfig, learning_rate, sequence_loss, set_trainable, train


class CarryTemporal(torch.nn.Module):
    """state <- state + mean|x| per timestep; output = state * x (a constant
    over channels would vanish in the next LayerNorm)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.scale = torch.nn.Parameter(torch.ones(()))

    def initial_state(self, batch: int, device: torch.device) -> torch.Tensor:
        return torch.zeros(batch, 1, 1, device=device)

    def forward(self, x: torch.Tensor, state: torch.Tensor, episode_start: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        outs = []
        for t in range(x.shape[1]):
            keep = (~episode_start[:, t]).float()[:, None, None]
            state = state * keep + self.scale * x[:, t].abs().mean(dim=(1, 2), keepdim=True)
            outs.append(state * x[:, t])
        return torch.stack(outs, dim=1), state


@dataclass
class FakeBatch:
    obs: dict[str, Any]
    actions: np.ndarray
    action_mask: np.ndarray
    loss_mask: np.ndarray
    episode_start: np.ndarray
    valid: np.ndarray
    stage: np.ndarray = field(default_factory=lambda: np.zeros(1))


def fake_batch(b: int = 2, t: int = 8, h: int = 4, seed: int = 0) -> FakeBatch:
    rng = np.random.default_rng(seed)
    start = np.zeros((b, t), bool)
    start[:, 0] = True
    return FakeBatch(
        obs={"proprio": rng.normal(size=(b, t, 2, 9)).astype(np.float32),
             "objects": rng.normal(size=(b, t, 3, 8)).astype(np.float32),
             "phase": np.zeros((b, t), np.int64), "instruction": ["tap pad a"] * b},
        actions=rng.uniform(-1, 1, (b, t, h, 16)).astype(np.float32),
        action_mask=np.ones((b, t, h), bool), loss_mask=np.ones((b, t), bool),
        episode_start=start, valid=np.ones((b, t), bool),
    )


def spec_for(cfg: ModelConfig) -> PolicySpec:
    return PolicySpec(name="single_step", model=cfg)


def test_tbptt_cuts_gradients_at_segment_boundaries_but_carries_the_state() -> None:
    from ltbench.learning.train import batch_tensors

    torch.manual_seed(0)
    cfg = ModelConfig(n_blocks=1)
    model = PolicyModel(cfg, temporal_factory=CarryTemporal)
    model.blocks[0].alpha.data.fill_(1.0)  # an open gate, as after training
    t = batch_tensors(fake_batch(), model)
    # gradient of the second segment's loss w.r.t. the first segment's inputs
    obs = t["obs"]
    obs["proprio"].requires_grad_(True)
    first = {k: v[:, :4] for k, v in obs.items()}
    second = {k: v[:, 4:] for k, v in obs.items()}
    _, state = model.loss(first, t["actions"][:, :4], t["action_mask"][:, :4],
                          t["loss_mask"][:, :4], t["episode_start"][:, :4])
    carried = [s.detach() for s in state]
    loss2, _ = model.loss(second, t["actions"][:, 4:], t["action_mask"][:, 4:],
                          t["loss_mask"][:, 4:], t["episode_start"][:, 4:], carried)
    loss2.backward()
    grad = obs["proprio"].grad
    assert grad is not None
    assert torch.all(grad[:, :4] == 0)  # nothing flows back across the boundary
    assert torch.any(grad[:, 4:] != 0)
    assert torch.any(carried[0] != 0)  # ... while the state did carry over
    fresh, _ = model.loss(second, t["actions"][:, 4:], t["action_mask"][:, 4:],
                          t["loss_mask"][:, 4:], t["episode_start"][:, 4:],
                          generator=torch.Generator().manual_seed(5))
    again, _ = model.loss(second, t["actions"][:, 4:], t["action_mask"][:, 4:],
                          t["loss_mask"][:, 4:], t["episode_start"][:, 4:], carried,
                          generator=torch.Generator().manual_seed(5))
    assert not torch.equal(fresh, again)  # the carried state changes the outcome


def test_segments_are_weighted_by_their_loss_bearing_timesteps() -> None:
    """With the second segment's loss masked out, the truncated-BPTT loss is
    exactly the first segment's own loss (weight 1), and a masked segment
    adds nothing."""
    from ltbench.learning.train import batch_tensors

    model = PolicyModel(ModelConfig(n_blocks=1))
    t = batch_tensors(fake_batch(t=8), model)
    t["loss_mask"][:, 4:] = False
    parts = sequence_loss(model, t, TrainConfig(segment=4),
                          torch.Generator().manual_seed(1), backward=False)
    first = {k: v[:, :4] for k, v in t["obs"].items()}
    with torch.no_grad():
        alone, _ = model.loss(first, t["actions"][:, :4], t["action_mask"][:, :4],
                              t["loss_mask"][:, :4], t["episode_start"][:, :4],
                              generator=torch.Generator().manual_seed(1))
    assert parts == pytest.approx(alone.item(), rel=1e-6)
    t["loss_mask"][:, :4] = False
    assert sequence_loss(model, t, TrainConfig(segment=4), backward=False) == 0.0


def test_frozen_parameters_do_not_change() -> None:
    torch.manual_seed(0)
    model = PolicyModel(ModelConfig(n_blocks=1, registers=2), temporal_factory=CarryTemporal)
    before = {k: v.detach().clone() for k, v in model.named_parameters()}
    kept = {id(p) for p in set_trainable(model, "temporal")}
    trainable = {k for k, p in model.named_parameters() if id(p) in kept}
    assert trainable == {"registers", "blocks.0.temporal.scale", "blocks.0.alpha"}
    batches = iter([fake_batch(seed=i) for i in range(5)])
    train(model, batches, TrainConfig(steps=5, trainable="temporal", lr=1e-2, warmup=0),
          spec_for(model.cfg), progress=False)
    for name, p in model.named_parameters():
        changed = not torch.equal(before[name], p.detach())
        assert changed == (name in trainable), name


def test_schedules() -> None:
    cos = TrainConfig(steps=100, warmup=10, lr=1.0, schedule="cosine")
    assert learning_rate(0, cos) == pytest.approx(0.1)
    assert learning_rate(9, cos) == pytest.approx(1.0)
    assert learning_rate(55, cos) == pytest.approx(0.5, abs=0.02)
    assert learning_rate(99, cos) < 0.01
    wsd = TrainConfig(steps=100, warmup=10, lr=1.0, schedule="wsd")
    assert learning_rate(50, wsd) == 1.0 and learning_rate(99, wsd) < 0.1
    with pytest.raises(ConfigError, match="schedule must be one of"):
        TrainConfig(schedule="linear")


def test_training_lowers_the_loss_and_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(n_blocks=1)
    model = PolicyModel(cfg)
    batch = fake_batch(b=8)
    batches = iter([batch] * 1000)
    losses = train(model, batches, TrainConfig(steps=40, lr=3e-3, warmup=5), spec_for(cfg),
                   out=tmp_path, progress=False)
    assert np.mean(losses[-10:]) < 0.7 * np.mean(losses[:10])
    loaded, spec = load_checkpoint(tmp_path)
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items(),
                              strict=True):
        assert torch.equal(a, b), k
    more = train(loaded, batches, TrainConfig(steps=50, lr=3e-3, warmup=5), spec,
                 out=tmp_path, progress=False)
    assert len(more) == 50 and more[:40] == losses  # resumed, not restarted

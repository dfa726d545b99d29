"""The shared model: shapes, the gate, flow matching, history indexing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from model_helpers import fake_obs

from ltbench.core.errors import ConfigError
from ltbench.learning.model import (
    GATE_INIT,
    ModelConfig,
    PolicyModel,
    history_index,
    instruction_features,
    sample_tau,
)


class ZeroTemporal(torch.nn.Module):
    """A temporal layer that counts timesteps in its state and outputs ones."""

    def initial_state(self, batch: int, device: torch.device) -> torch.Tensor:
        return torch.zeros(batch, device=device)

    def forward(self, x: torch.Tensor, state: torch.Tensor, episode_start: torch.Tensor
                ) -> tuple[torch.Tensor, torch.Tensor]:
        for t in range(x.shape[1]):
            state = torch.where(episode_start[:, t], torch.zeros_like(state), state) + 1
        return torch.ones_like(x), state


def test_config_errors_give_expected_and_actual() -> None:
    with pytest.raises(ConfigError, match="Got 30 for `d_model` and 4 for `n_heads`"):
        ModelConfig(d_model=30, n_heads=4)
    with pytest.raises(ConfigError, match="unknown cameras"):
        ModelConfig(cameras=("front",))


def test_loss_and_sample_shapes_with_a_temporal_layer() -> None:
    cfg = ModelConfig(registers=2)
    model = PolicyModel(cfg, temporal_factory=lambda c: ZeroTemporal())
    b, t = 3, 5
    obs = fake_obs(b, t, cfg)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    loss, states = model.loss(obs, torch.randn(b, t, cfg.chunk, 16),
                              torch.ones(b, t, cfg.chunk, dtype=torch.bool),
                              torch.ones(b, t, dtype=torch.bool), start)
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert [s.tolist() for s in states] == [[5.0] * b] * cfg.n_blocks
    one = {k: v[:, :1] for k, v in obs.items()}
    chunk, new = model.sample(one, states, torch.zeros(b, 1, dtype=torch.bool))
    assert chunk.shape == (b, cfg.chunk, 16)
    assert [s.tolist() for s in new] == [[6.0] * b] * cfg.n_blocks


def test_the_gate_starts_at_tanh_0_001() -> None:
    model = PolicyModel(ModelConfig(), temporal_factory=lambda c: ZeroTemporal())
    for block in model.blocks:
        assert block.alpha is not None
        assert torch.allclose(block.alpha, torch.full_like(block.alpha, GATE_INIT))


def test_masked_timesteps_carry_no_loss() -> None:
    cfg = ModelConfig()
    model = PolicyModel(cfg)
    b, t = 2, 4
    obs = fake_obs(b, t, cfg)
    actions = torch.randn(b, t, cfg.chunk, 16)
    am = torch.ones(b, t, cfg.chunk, dtype=torch.bool)
    start = torch.zeros(b, t, dtype=torch.bool)
    lm = torch.zeros(b, t, dtype=torch.bool)
    lm[:, 0] = True
    g = torch.Generator().manual_seed(1)
    base, _ = model.loss(obs, actions, am, lm, start, generator=g)
    actions2 = actions.clone()
    actions2[:, 1:] += 100.0  # change only masked timesteps
    g = torch.Generator().manual_seed(1)
    same, _ = model.loss(obs, actions2, am, lm, start, generator=g)
    assert torch.allclose(base, same)


def test_sequence_action_forcing_draws_tau_per_chunk_and_the_ablation_shares_it() -> None:
    g = torch.Generator().manual_seed(0)
    per_chunk = sample_tau((4, 16), g, torch.device("cpu"))
    assert (per_chunk.std(dim=1) > 0.05).all()  # chunks of one sequence differ
    shared = sample_tau((4, 1), g, torch.device("cpu")).expand(4, 16)
    assert (shared.std(dim=1) == 0).all()
    big = sample_tau((200_000,), g, torch.device("cpu"))
    assert 0 <= big.min() and big.max() <= 0.999
    # u ~ Beta(1.5, 1) has mean 0.6, so tau = 0.999 (1 - u) has mean ~0.3996
    assert abs(big.mean().item() - 0.999 * 0.4) < 0.005


def test_history_index_never_crosses_an_episode_start() -> None:
    start = torch.tensor([[True, False, False, True, False, False, False]])
    assert history_index(start, 2).tolist() == [[0, 0, 0, 3, 3, 3, 4]]


def test_instruction_features_are_stable_bags_of_words() -> None:
    a = instruction_features(["tap pad A, then pad B"], 32)
    b = instruction_features(["tap pad a then pad b"], 32)
    assert torch.equal(a, b) and a.sum() == 6
    texts = ["press the button", "tap pad A, then pad B", "press the button"]
    mixed = instruction_features(texts, 32)  # each distinct text hashed once
    assert all(torch.equal(mixed[i], instruction_features([t], 32)[0])
               for i, t in enumerate(texts))
    assert instruction_features([], 32).shape == (0, 32)


def test_the_flow_head_samples_both_modes_of_a_bimodal_target() -> None:
    torch.manual_seed(0)
    cfg = ModelConfig(d_model=32, n_blocks=1, chunk=1, n_objects=0, denoise_steps=8)
    model = PolicyModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), lr=3e-3)
    b = 256
    obs = fake_obs(b, 1, cfg)
    obs["proprio"].zero_()
    del obs["objects"]
    ones = torch.ones(b, 1, cfg.chunk, dtype=torch.bool)
    for _ in range(300):
        sign = torch.randint(0, 2, (b, 1, 1, 1)).float() * 2 - 1
        target = (0.8 * sign).expand(b, 1, 1, 16).clone()
        loss, _ = model.loss(obs, target, ones, ones[..., 0], ones[..., 0])
        opt.zero_grad()
        loss.backward()
        opt.step()
    g = torch.Generator().manual_seed(3)
    chunk, _ = model.sample({k: v[:, :1] for k, v in obs.items()}, model.initial_state(b),
                            ones[:, :, 0], generator=g)
    first = chunk[:, 0, 0].numpy()
    high, low = np.mean(first > 0.4), np.mean(first < -0.4)
    assert high > 0.25 and low > 0.25, (high, low)  # both modes, few in between
    assert np.mean(np.abs(first) < 0.2) < 0.15

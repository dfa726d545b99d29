"""The KV-cache attention temporal layer and the kv_transformer policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import loss_reaches_every_temporal_parameter

import ltbench
from ltbench.baselines import kv_transformer
from ltbench.baselines.kv_transformer import KVAttention, episode_positions, kv_layer
from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs
from ltbench.learning.learned import _select_state, save_checkpoint
from ltbench.learning.model import ModelConfig

torch.set_num_threads(1)

D, HEADS, TOKENS = 32, 4, 5


def layer(max_context: int = 64) -> KVAttention:
    torch.manual_seed(0)
    return KVAttention(D, HEADS, TOKENS, max_context=max_context)


def inputs(b: int = 3, t: int = 11, seed: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = 2 * torch.randn(b, t, TOKENS, D, generator=g)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    start[1, 5] = start[1, 8] = True
    start[2, 3] = start[2, 4] = True
    return x, start


def run(lay: KVAttention, x: torch.Tensor, start: torch.Tensor, state: dict,
        cuts: list[int]) -> tuple[torch.Tensor, dict]:
    """The layer over x in segments ending at ``cuts``, the cache carried."""
    outs, s0 = [], 0
    for s1 in [*cuts, x.shape[1]]:
        out, state = lay(x[:, s0:s1], state, start[:, s0:s1])
        outs.append(out)
        s0 = s1
    return torch.cat(outs, 1), state


def valid_entries(state: dict, b: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Environment b's cached keys and values of its current episode."""
    m = state["valid"][b]
    return state["k"][b, m], state["v"][b, m]


def test_whole_sequence_equals_segments_equals_steps() -> None:
    lay = layer()
    x, start = inputs()
    state = lay.initial_state(3, "cpu")
    whole, s_whole = run(lay, x, start, state, [])
    for cuts in ([3, 7, 8], list(range(1, x.shape[1]))):
        other, s_other = run(lay, x, start, state, cuts)
        torch.testing.assert_close(other, whole, atol=1e-5, rtol=0)
        for b in range(3):
            for a, c in zip(valid_entries(s_other, b), valid_entries(s_whole, b), strict=True):
                torch.testing.assert_close(a, c, atol=1e-5, rtol=0)


def test_attention_is_causal_in_time_and_sees_the_whole_current_timestep() -> None:
    lay = layer()
    x, start = inputs()
    x, start = x[:1], start[:1]
    out, _ = lay(x, lay.initial_state(1, "cpu"), start)
    later = x.clone()
    later[:, 6:] = torch.randn(1, 5, TOKENS, D)
    out_l, _ = lay(later, lay.initial_state(1, "cpu"), start)
    torch.testing.assert_close(out_l[:, :6], out[:, :6], atol=1e-6, rtol=0)
    own = x.clone()
    own[:, 4, -1] = torch.randn(D)  # the last token of timestep 4 moves every token's output there
    out_o, _ = lay(own, lay.initial_state(1, "cpu"), start)
    assert ((out_o[0, 4] - out[0, 4]).abs().amax(-1) > 1e-4).all()


def test_permuting_the_batch_permutes_the_outputs() -> None:
    lay = layer()
    x, start = inputs()
    _, state = lay(x, lay.initial_state(3, "cpu"), start)  # a filled, uneven cache
    perm = torch.tensor([2, 0, 1])
    y = torch.randn(3, 2, TOKENS, D)
    no_start = torch.zeros(3, 2, dtype=torch.bool)
    out, _ = lay(y, state, no_start)
    out_p, _ = lay(y[perm], {k: v[perm] for k, v in state.items()}, no_start)
    torch.testing.assert_close(out_p, out[perm], atol=1e-6, rtol=0)


def test_a_reset_isolates_each_environment() -> None:
    lay = layer()
    x, start = inputs()
    x, start = x[:2], start[:2].clone()
    start[1] = False
    start[1, 6] = True
    out, _ = lay(x, lay.initial_state(2, "cpu"), start)
    changed = x.clone()
    changed[1, :6] = torch.randn(6, TOKENS, D)
    out_c, _ = lay(changed, lay.initial_state(2, "cpu"), start)
    torch.testing.assert_close(out_c[1, 6:], out[1, 6:], atol=1e-6, rtol=0)
    assert (out_c[1, :6] - out[1, :6]).abs().max() > 1e-3
    torch.testing.assert_close(out_c[0], out[0], atol=1e-6, rtol=0)
    alone, _ = lay(x[:1], lay.initial_state(1, "cpu"), start[:1])
    torch.testing.assert_close(out[0], alone[0], atol=1e-6, rtol=0)


def test_a_policy_reset_of_some_environments_clears_their_cache() -> None:
    lay = layer()
    x, start = inputs()
    _, state = lay(x, lay.initial_state(3, "cpu"), start)
    mask = torch.tensor([True, False, False])
    state = _select_state(mask, lay.initial_state(3, "cpu"), state)
    assert state["valid"].sum(1).tolist() == [0, 3, 7]
    y, begin = torch.randn(3, 1, TOKENS, D), torch.tensor([[True], [False], [False]])
    out, _ = lay(y, state, begin)
    fresh, _ = lay(y[:1], lay.initial_state(1, "cpu"), begin[:1])
    torch.testing.assert_close(out[0], fresh[0], atol=1e-6, rtol=0)


def test_the_cache_grows_and_max_context_is_enforced() -> None:
    lay = layer(max_context=8)
    state = lay.initial_state(2, "cpu")
    start = torch.ones(2, 1, dtype=torch.bool)
    sizes = []
    for _ in range(8):
        _, state = lay(torch.randn(2, 1, TOKENS, D), state, start)
        start = torch.zeros(2, 1, dtype=torch.bool)
        sizes.append(state["k"].shape[1])
    assert sizes == list(range(1, 9))
    with pytest.raises(ConfigError, match=r"9 timesteps .* max_context=8"):
        lay(torch.randn(2, 1, TOKENS, D), state, start)
    _, state = lay(torch.randn(2, 1, TOKENS, D), state, torch.ones(2, 1, dtype=torch.bool))
    assert state["k"].shape[1] == 1  # a new episode starts an empty cache
    with pytest.raises(ConfigError, match="need max_context >= context_length"):
        kv_transformer.make(context_length=128, max_context=64)


def test_positions_count_from_each_episode_start() -> None:
    start = torch.tensor([[False, False, True, False], [True, False, False, True]])
    assert episode_positions(torch.tensor([5, 2]), start).tolist() == [[5, 6, 0, 1],
                                                                       [0, 1, 2, 0]]


def test_model_loss_trains_every_attention_parameter() -> None:
    cfg = ModelConfig(registers=4, temporal="kv_transformer")
    states = loss_reaches_every_temporal_parameter(cfg, kv_layer)
    assert states[0]["valid"].sum(1).tolist() == [6, 3]


def test_policy_acts_and_a_checkpoint_gives_the_same_actions(tmp_path: Path) -> None:
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    try:
        policy = kv_transformer.make(env, seed=3, model={"registers": 4})
        assert policy.metadata.name == "kv_transformer"
        assert not policy.metadata.constant_memory
        save_checkpoint(tmp_path, policy.model, policy.spec)
        loaded = kv_transformer.make(checkpoint=tmp_path, seed=3)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            a = policy.act(batch_obs(obs))
            assert a.shape == (1, 16) and a.dtype == np.float32
            np.testing.assert_array_equal(loaded.act(batch_obs(obs)), a)
            obs, *_ = env.step(a[0])
        assert policy.states[0]["k"].shape[1] == 3
    finally:
        env.close()

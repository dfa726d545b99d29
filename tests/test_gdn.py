"""The Gated DeltaNet temporal layer and the GDN policy."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from model_helpers import fake_obs, loss_reaches_every_temporal_parameter

import ltbench
from ltbench.baselines import gdn
from ltbench.baselines.gdn import (
    GatedDeltaNet,
    gdn_layer,
    gdn_parameter_count,
    ttt_layer_parameter_count,
)
from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs
from ltbench.learning.learned import save_checkpoint
from ltbench.learning.model import ModelConfig, PolicyModel, count_parameters

torch.set_num_threads(1)

D, HEADS, TOKENS = 32, 4, 5


def layer(dtype: torch.dtype = torch.float32, chunk_tokens: int = 12) -> GatedDeltaNet:
    """Two timesteps per chunk, so resets fall inside chunks."""
    torch.manual_seed(0)
    return GatedDeltaNet(D, HEADS, TOKENS, chunk_tokens=chunk_tokens).to(dtype)


def inputs(b: int = 3, t: int = 11, dtype: torch.dtype = torch.float32, seed: int = 1,
           ) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = 2 * torch.randn(b, t, TOKENS, D, generator=g).to(dtype)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[0, 0] = True
    start[1, 5] = start[1, 8] = True  # mid-chunk and at a chunk's start
    start[2, 3] = start[2, 4] = True  # back to back
    return x, start


def random_state(lay: GatedDeltaNet, b: int, seed: int = 2) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {k: torch.randn(v.shape, generator=g).to(v.dtype)
            for k, v in lay.initial_state(b, "cpu").items()}


def run(lay: GatedDeltaNet, x: torch.Tensor, start: torch.Tensor,
        state: dict[str, torch.Tensor], cuts: list[int]) -> tuple[torch.Tensor, dict]:
    """The layer over x in segments ending at ``cuts``, the state carried."""
    outs, s0 = [], 0
    for s1 in [*cuts, x.shape[1]]:
        out, state = lay(x[:, s0:s1], state, start[:, s0:s1])
        outs.append(out)
        s0 = s1
    return torch.cat(outs, 1), state


@pytest.mark.parametrize("chunk_tokens", [12, 5])  # chunks of two timesteps, and of one
@pytest.mark.parametrize(("dtype", "tol"), [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_chunked_form_equals_recurrent_form_with_resets(dtype: torch.dtype, tol: float,
                                                        chunk_tokens: int) -> None:
    lay = layer(dtype, chunk_tokens)
    x, start = inputs(dtype=dtype)
    state = random_state(lay, 3)
    out_chunk, s_chunk = lay(x, state, start)
    lay.form = "recurrent"
    out_rec, s_rec = lay(x, state, start)
    assert out_chunk.abs().max() > 0.1
    torch.testing.assert_close(out_chunk, out_rec, atol=tol, rtol=0)
    for key in s_rec:
        torch.testing.assert_close(s_chunk[key], s_rec[key], atol=tol, rtol=0)


@pytest.mark.parametrize("chunk_tokens", [12, 5])
@pytest.mark.parametrize("resets_inside", [True, False])
def test_chunked_form_gradients_equal_the_recurrent_forms(chunk_tokens: int,
                                                          resets_inside: bool) -> None:
    """The written-out backwards (state scan, convolution taps, norms) against
    autograd through the recurrent reference: every input and parameter."""
    lay = layer(torch.float64, chunk_tokens)
    x, start = inputs(dtype=torch.float64)
    if not resets_inside:  # the convolution's unmasked taps
        start[:, 1:] = False
    state = random_state(lay, 3)
    x.requires_grad_()
    grads = []
    for form in ("chunk", "recurrent"):
        lay.form = form
        out, new = lay(x, state, start)
        loss = (out * torch.linspace(-1, 1, out.shape[-1], dtype=out.dtype)).sum() \
            + new["S"].square().sum() + new["conv"].sum()
        grads.append(torch.autograd.grad(loss, [x, *lay.parameters()]))
    for chunk, recurrent in zip(*grads, strict=True):
        torch.testing.assert_close(chunk, recurrent, atol=1e-10, rtol=1e-10)


def test_the_written_out_backwards_pass_gradcheck() -> None:
    torch.manual_seed(0)
    x, state = (torch.randn(2, 5, 3, 6, dtype=torch.float64, requires_grad=True),
                torch.randn(2, 3, 3, 6, dtype=torch.float64, requires_grad=True))
    conv_w = torch.randn(6, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(gdn._TimeConv.apply, (x, state, conv_w))
    y = torch.randn(2, 5, 3, 2 * (2 * 3 + 4), dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda z: gdn._QKV.apply(z, 2, 3, 4, 0.5), (y,))
    k = torch.nn.functional.normalize(torch.randn(6, 4, 3, dtype=torch.float64), dim=-1)
    g = -torch.rand(6, 4, dtype=torch.float64).cumsum(-1)
    keep = torch.tensor([1.0, 0.0, 1.0, 1.0, 0.0, 1.0], dtype=torch.float64)
    assert torch.autograd.gradcheck(lambda *a: gdn._StepCarry.apply(*a, keep), (
        k.requires_grad_(), torch.randn(6, 4, 2, dtype=torch.float64, requires_grad=True),
        g.requires_grad_(), torch.rand(6, 4, dtype=torch.float64, requires_grad=True)))
    trans = (0.5 * torch.randn(5, 2, 3, 3, dtype=torch.float64)).requires_grad_()
    assert torch.autograd.gradcheck(gdn._StateScan.apply,
                                    (trans, x[:, :, :3].transpose(0, 1), state[:, 0]))


@pytest.mark.parametrize("form", ["chunk", "recurrent"])
def test_whole_sequence_equals_segments_equals_steps(form: str) -> None:
    lay = layer()
    lay.form = form
    x, start = inputs()
    state = random_state(lay, 3)
    whole, s_whole = run(lay, x, start, state, [])
    segments, s_seg = run(lay, x, start, state, [3, 7, 8])
    steps, s_step = run(lay, x, start, state, list(range(1, x.shape[1])))
    for other, s_other in ((segments, s_seg), (steps, s_step)):
        torch.testing.assert_close(other, whole, atol=1e-5, rtol=0)
        for key in s_whole:
            torch.testing.assert_close(s_other[key], s_whole[key], atol=1e-5, rtol=0)


def test_permuting_the_batch_permutes_the_outputs() -> None:
    lay = layer()
    x, start = inputs()
    state = random_state(lay, 3)
    perm = torch.tensor([2, 0, 1])
    out, new = lay(x, state, start)
    out_p, new_p = lay(x[perm], {k: v[perm] for k, v in state.items()}, start[perm])
    torch.testing.assert_close(out_p, out[perm], atol=1e-6, rtol=0)
    for key in new:
        torch.testing.assert_close(new_p[key], new[key][perm], atol=1e-6, rtol=0)


def test_a_reset_isolates_each_environment() -> None:
    lay = layer()
    x, start = inputs()
    x, start = x[:2], start[:2].clone()
    start[1] = False
    start[1, 6] = True  # env 1 resets at timestep 6
    state = random_state(lay, 2)
    out, new = lay(x, state, start)
    changed = x.clone()
    changed[1, :6] = torch.randn(6, TOKENS, D)
    other = {k: v.clone() for k, v in state.items()}
    for v in other.values():
        v[1] = torch.randn(v.shape[1:])  # and a different incoming state
    out_c, new_c = lay(changed, other, start)
    torch.testing.assert_close(out_c[1, 6:], out[1, 6:], atol=1e-6, rtol=0)
    assert (out_c[1, :6] - out[1, :6]).abs().max() > 1e-3  # the change shows before the reset
    torch.testing.assert_close(out_c[0], out[0], atol=1e-6, rtol=0)
    alone, _ = lay(x[:1], {k: v[:1] for k, v in state.items()}, start[:1])
    torch.testing.assert_close(out[0], alone[0], atol=1e-6, rtol=0)
    for key in new:
        torch.testing.assert_close(new_c[key], new[key], atol=1e-6, rtol=0)


def test_state_size_at_step_8192_equals_step_1() -> None:
    lay = GatedDeltaNet(8, 2, 2)
    with torch.inference_mode():
        one = lay(torch.randn(1, 1, 2, 8), lay.initial_state(1, "cpu"),
                  torch.ones(1, 1, dtype=torch.bool))[1]
        state = lay.initial_state(1, "cpu")
        for i in range(8):
            start = torch.zeros(1, 1024, dtype=torch.bool)
            start[0, 0] = i == 0
            _, state = lay(torch.randn(1, 1024, 2, 8), state, start)
    assert {k: v.shape for k, v in state.items()} == {k: v.shape for k, v in one.items()}
    assert all(torch.isfinite(v).all() for v in state.values())


@pytest.mark.parametrize(("d", "heads"), [(64, 4), (128, 4), (1024, 16)])
def test_parameter_count_matches_the_ttt_layer(d: int, heads: int) -> None:
    lay = gdn_layer(ModelConfig(d_model=d, n_heads=heads, registers=16))
    n = count_parameters(lay)
    assert n == gdn_parameter_count(d, heads, lay.head_k_dim, lay.head_v_dim)
    assert abs(n - ttt_layer_parameter_count(d, heads)) <= 0.05 * ttt_layer_parameter_count(
        d, heads)


def test_ttt_layer_size_formula() -> None:
    # d 64, 4 heads of 16: 4 * 64^2 + 4 * (8 * 16^2 + 5 * 16) + 64 * 4 + 4
    assert ttt_layer_parameter_count(64, 4) == 16384 + 8512 + 260


def test_an_unreachable_parameter_target_is_refused() -> None:
    with pytest.raises(ConfigError, match="Got 10 for `match_params_to`"):
        GatedDeltaNet.for_model(ModelConfig(), match_params_to=10)
    with pytest.raises(ConfigError, match="form must be one of"):
        GatedDeltaNet(8, 2, 2, form="fused")


def test_model_loss_trains_every_gdn_parameter() -> None:
    cfg = ModelConfig(registers=4, temporal="gdn")
    states = loss_reaches_every_temporal_parameter(cfg, gdn_layer)
    assert states[0]["S"].shape == (2, HEADS, 12, 24)


def test_a_sequence_cut_from_mid_episode_trains_as_one_that_starts_it() -> None:
    """GDN counts no timesteps, so a training sequence's true start step
    (which moves the TTT layer's RoPE index) changes nothing: the same loss,
    its state fresh at the first step either way."""
    from ltbench.learning.train import TrainConfig, sequence_loss

    cfg = ModelConfig(registers=4, temporal="gdn")
    torch.manual_seed(0)
    model = PolicyModel(cfg, gdn_layer)
    b, t = 2, 6
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    batch = {"obs": fake_obs(b, t, cfg), "actions": torch.randn(b, t, cfg.chunk, 16),
             "action_mask": torch.ones(b, t, cfg.chunk, dtype=torch.bool),
             "loss_mask": torch.ones(b, t, dtype=torch.bool), "episode_start": start}
    losses = [sequence_loss(model, {**batch, "start_step": first}, TrainConfig(steps=1, segment=3),
                            torch.Generator().manual_seed(5), backward=False)
              for first in (None, torch.tensor([0, 40]))]
    assert losses[0] == pytest.approx(losses[1], rel=1e-6, abs=0)


def test_policy_acts_and_a_checkpoint_gives_the_same_actions(tmp_path: Path) -> None:
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    try:
        policy = gdn.make(env, seed=3, model={"registers": 4})
        assert policy.metadata.name == "gdn" and policy.context_length == 64
        assert policy.metadata.constant_memory
        save_checkpoint(tmp_path, policy.model, policy.spec)
        loaded = gdn.make(checkpoint=tmp_path, seed=3)
        obs, _ = env.reset(seed=0)
        for _ in range(3):
            a = policy.act(batch_obs(obs))
            assert a.shape == (1, 16) and a.dtype == np.float32
            np.testing.assert_array_equal(loaded.act(batch_obs(obs)), a)
            obs, *_ = env.step(a[0])
    finally:
        env.close()

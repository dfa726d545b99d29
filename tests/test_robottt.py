"""RoboTTT: the TTT temporal layer (inner gradient, outer gradients, the scan's
equivalences, resets, the state's size) and the policy (single-step init,
acting, save and load)."""

from __future__ import annotations

import dataclasses
import itertools
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from model_helpers import fake_obs

import ltbench
from ltbench.core.errors import ConfigError
from ltbench.core.policy import batch_obs
from ltbench.learning.learned import LearnedPolicy, PolicySpec, save_checkpoint
from ltbench.learning.model import COMMITS, GATE_INIT, ModelConfig, PolicyModel
from ltbench.robottt.policy import init_from_single_step, make
from ltbench.robottt.ttt import (
    TTTLayer,
    inner_grad,
    inner_loss,
    positions,
    state_numel,
    temporal_name,
    token_indices,
    ttt_factory,
)

torch.set_num_threads(1)
F64 = torch.float64
SMALL: dict[str, Any] = {"d_model": 32, "n_blocks": 2, "chunk": 3, "registers": 2}


def layer(fast_model: str = "mlp", d: int = 8, heads: int = 2, n_tokens: int = 4,
          index: list[int] | None = None, group: int = 16, seed: int = 0) -> TTTLayer:
    torch.manual_seed(seed)
    return TTTLayer(d, heads, n_tokens, range(n_tokens) if index is None else index,
                    fast_model=fast_model, checkpoint_group=group)


def fast_weights(fast_model: str, b: int, nh: int, hd: int, g: torch.Generator
                 ) -> tuple[torch.Tensor, ...]:
    widths = [hd, 4 * hd, hd] if fast_model == "mlp" else [hd, hd]
    out: list[torch.Tensor] = []
    for d_in, d_out in itertools.pairwise(widths):
        out += [torch.randn(b, nh, d_in, d_out, generator=g, dtype=F64) * 0.5,
                torch.randn(b, nh, d_out, generator=g, dtype=F64) * 0.1]
    return tuple(out)


def starts(b: int, t: int) -> torch.Tensor:
    s = torch.zeros(b, t, dtype=torch.bool)
    s[:, 0] = True
    return s


def set_gates(model: PolicyModel, value: float) -> None:
    """Set every block's ``alpha`` (the gate is ``tanh(alpha)``)."""
    for name, p in model.named_parameters():
        if name.endswith(".alpha"):
            p.data.fill_(value)


def close(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor], tol: float) -> bool:
    return a.keys() == b.keys() and all(
        torch.allclose(a[k].double(), b[k].double(), atol=tol, rtol=0) for k in a)


# ------------------------------------------------------------ inner gradient
@pytest.mark.parametrize("fast_model", ["mlp", "linear"])
def test_the_analytic_inner_gradient_equals_autograd(fast_model: str) -> None:
    g = torch.Generator().manual_seed(0)
    b, nh, n, hd = 2, 3, 5, 4
    w = tuple(p.requires_grad_() for p in fast_weights(fast_model, b, nh, hd, g))
    k, v = (torch.randn(b, nh, n, hd, generator=g, dtype=F64) for _ in range(2))
    coef = torch.rand(b, nh, n, generator=g, dtype=F64)
    ln_w = 1 + torch.randn(nh, hd, generator=g, dtype=F64) * 0.3
    ln_b = torch.randn(nh, hd, generator=g, dtype=F64) * 0.3
    expected = torch.autograd.grad(inner_loss(w, k, v, coef, ln_w, ln_b), w)
    got = inner_grad(w, k, v, coef, ln_w, ln_b)
    assert len(got) == len(expected) == (4 if fast_model == "mlp" else 2)
    for a, e in zip(got, expected, strict=True):
        assert a.shape == e.shape
        assert torch.allclose(a, e, atol=1e-10, rtol=0), (a - e).abs().max()


@pytest.mark.parametrize(("fast_model", "group"), [("mlp", 16), ("linear", 16), ("linear", 2)])
def test_outer_gradients_through_the_inner_loop_pass_gradcheck(fast_model: str,
                                                                group: int) -> None:
    net = layer(fast_model, d=4, heads=2, n_tokens=3, index=[1, 2], group=group).double()
    b, t = 2, 3
    g = torch.Generator().manual_seed(1)
    x = torch.randn(b, t, 3, 4, generator=g, dtype=F64, requires_grad=True)
    w = tuple(p.requires_grad_() for p in fast_weights(fast_model, b, 2, 2, g))
    start = torch.zeros(b, t, dtype=torch.bool)
    start[0, 2] = True  # one row resets to W0 mid-sequence
    names = net.state_names

    def run(x: torch.Tensor, *w: torch.Tensor) -> tuple[torch.Tensor, ...]:
        state = {**dict(zip(names, w, strict=True)), "pos": torch.tensor([3, 0])}
        out, new = net(x, state, start)
        return (out, *(new[k] for k in names))

    assert torch.autograd.gradcheck(run, (x, *w), eps=1e-6, atol=1e-6)


def test_w0_the_inner_lr_and_the_projections_learn_through_the_policy_loss() -> None:
    cfg = ModelConfig(**SMALL, temporal=temporal_name())
    torch.manual_seed(0)
    model = PolicyModel(cfg, ttt_factory)
    b, t = 2, 3
    loss, _ = model.loss(fake_obs(b, t, cfg), torch.randn(b, t, cfg.chunk, 16),
                         torch.ones(b, t, cfg.chunk, dtype=torch.bool),
                         torch.ones(b, t, dtype=torch.bool), starts(b, t))
    loss.backward()
    for block in model.blocks:
        ttt = block.temporal
        assert isinstance(ttt, TTTLayer)
        learned = [*ttt.w0, ttt.lr_proj.weight, ttt.lr_proj.bias, ttt.q_proj.weight,
                   ttt.k_proj.weight, ttt.v_proj.weight, ttt.o_proj.weight]
        for p in learned:
            assert p.grad is not None and p.grad.abs().max() > 0


# -------------------------------------------------------------------- scan
@pytest.mark.parametrize("fast_model", ["mlp", "linear"])
def test_whole_sequence_equals_segments_equals_steps(fast_model: str) -> None:
    net = layer(fast_model, group=3)
    b, t = 3, 8
    x = torch.randn(b, t, 4, 8)
    start = starts(b, t)
    start[1, 5] = True
    with torch.no_grad():
        whole, end = net(x, net.initial_state(b), start)
        state = net.initial_state(b)
        parts = []
        for sl in (slice(0, 3), slice(3, 8)):
            out, state = net(x[:, sl], state, start[:, sl])
            parts.append(out)
        assert torch.allclose(torch.cat(parts, 1), whole, atol=1e-5, rtol=0)
        assert close(state, end, 1e-5)
        state = net.initial_state(b)
        for i in range(t):
            out, state = net(x[:, i:i + 1], state, start[:, i:i + 1])
            assert torch.allclose(out[:, 0], whole[:, i], atol=1e-5, rtol=0)
        assert close(state, end, 1e-5)
    assert end["pos"].tolist() == [8, 3, 8]
    assert (end["w1"] - net.w0[0]).abs().max() > 1e-4  # the fast weights moved


def test_checkpointed_groups_give_the_same_gradients() -> None:
    b, t = 2, 7
    x = torch.randn(b, t, 4, 8)
    grads = []
    for group in (0, 2):
        net = layer(group=group)
        out, state = net(x, net.initial_state(b), starts(b, t))
        (out.square().sum() + state["w2"].sum()).backward()
        grads.append([p.grad for p in net.parameters()])
    for a, c in zip(*grads, strict=True):
        assert a is not None and c is not None
        assert torch.allclose(a, c, atol=1e-5, rtol=1e-4)


def test_the_policy_model_steps_as_it_trains() -> None:
    """Step-by-step velocity passes with the training-time (noised) action
    tokens give what one pass over the whole sequence gives, segments too."""
    cfg = ModelConfig(**SMALL, temporal=temporal_name())
    torch.manual_seed(0)
    model = PolicyModel(cfg, ttt_factory).eval()
    set_gates(model, 0.5)  # make the temporal path matter
    b, t = 2, 5
    start = starts(b, t)
    start[0, 3] = True
    obs = fake_obs(b, t, cfg)
    noisy = torch.randn(b, t, cfg.chunk, 16)
    tau = 0.75 * torch.rand(b, t)  # inference-like flow times (velocity divides by 1 - tau)

    def run(sl: slice, states: list) -> tuple[torch.Tensor, list]:
        o = {k: v[:, sl] for k, v in obs.items()}
        n = o["proprio"].shape[1]
        vl, q = model.encode(o, start[:, sl])
        v, states = model.velocity(vl, q, noisy[:, sl].reshape(b * n, cfg.chunk, 16),
                                   tau[:, sl].reshape(-1), (b, n), states, start[:, sl])
        return v.reshape(b, n, cfg.chunk, 16), states

    with torch.no_grad():
        whole, _ = run(slice(0, t), model.initial_state(b))
        first, states = run(slice(0, 2), model.initial_state(b))
        rest, _ = run(slice(2, t), states)
        assert torch.allclose(torch.cat([first, rest], 1), whole, atol=1e-5, rtol=0)
        states = model.initial_state(b)
        for i in range(t):
            v, states = run(slice(i, i + 1), states)
            assert torch.allclose(v[:, 0], whole[:, i], atol=1e-5, rtol=0)
    # the memory is used: a different first timestep changes the last velocity
    obs["proprio"][:, 0] += 1.0
    with torch.no_grad():
        changed, _ = run(slice(0, t), model.initial_state(b))
    assert (changed[1, -1] - whole[1, -1]).abs().max() > 1e-4
    assert torch.allclose(changed[0, -2:], whole[0, -2:], atol=1e-5)  # row 0 reset at t=3


def test_a_reset_isolates_environments_and_the_batch_permutes() -> None:
    net = layer()
    b, t = 3, 6
    x = torch.randn(b, t, 4, 8)
    start = starts(b, t)
    start[0, 3] = True
    with torch.inference_mode():
        out, end = net(x, net.initial_state(b), start)
        fresh, fresh_end = net(x[:1, 3:], net.initial_state(1), start[:1, 3:])
        assert torch.allclose(out[:1, 3:], fresh, atol=1e-5, rtol=0)
        assert close({k: v[:1] for k, v in end.items()}, fresh_end, 1e-5)
        for i in (1, 2):  # the other rows as if run alone
            alone, _ = net(x[i:i + 1], net.initial_state(1), start[i:i + 1])
            assert torch.allclose(out[i:i + 1], alone, atol=1e-5, rtol=0)
        perm = torch.tensor([2, 0, 1])
        p_out, p_end = net(x[perm], net.initial_state(b), start[perm])
        assert torch.allclose(p_out, out[perm], atol=1e-5, rtol=0)
        assert close(p_end, {k: v[perm] for k, v in end.items()}, 1e-5)


def test_positions_count_timesteps_since_the_episode_start() -> None:
    start = torch.tensor([[False, False, True, False], [True, False, False, False]])
    assert positions(torch.tensor([5, 9]), start).tolist() == [[5, 6, 0, 1], [0, 1, 2, 3]]


def test_a_sequence_cut_from_mid_episode_trains_at_the_positions_inference_uses(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """The loader cuts training sequences anywhere in an episode; the RoPE
    index must then count from the sequence's true start step (inference
    counts from the episode's start), across truncated-BPTT segments too,
    while the fast weights still start from ``W0``."""
    import ltbench.robottt.ttt as ttt_module
    from ltbench.learning.train import TrainConfig, sequence_loss, starting_state

    cfg = ModelConfig(**SMALL, temporal=temporal_name())
    torch.manual_seed(0)
    model = PolicyModel(cfg, ttt_factory)
    b, t = 2, 6
    batch = {"obs": fake_obs(b, t, cfg), "actions": torch.randn(b, t, cfg.chunk, 16),
             "action_mask": torch.ones(b, t, cfg.chunk, dtype=torch.bool),
             "loss_mask": torch.ones(b, t, dtype=torch.bool), "episode_start": starts(b, t),
             "start_step": torch.tensor([0, 40])}
    seen: list[list[list[int]]] = []
    real = ttt_module.positions

    def recording(pos0: torch.Tensor, episode_start: torch.Tensor) -> torch.Tensor:
        out = real(pos0, episode_start)
        seen.append(out.tolist())
        return out

    monkeypatch.setattr(ttt_module, "positions", recording)
    sequence_loss(model, batch, TrainConfig(steps=1, segment=3), backward=False)
    per_layer = len(seen) // 2  # two segments, every block's layer once each
    first, second = seen[0], seen[per_layer]
    assert first == [[0, 1, 2], [40, 41, 42]] and second == [[3, 4, 5], [43, 44, 45]]
    # the mid-episode row still starts from W0, like the row that starts its episode
    states, start = starting_state(model, batch)
    fresh = model.initial_state(b)
    assert start[:, 0].tolist() == [True, False]
    for got, want in zip(states, fresh, strict=True):
        assert all(torch.equal(got[k], want[k]) for k in got if k != "pos")
    seen.clear()
    sequence_loss(model, {**batch, "start_step": None}, TrainConfig(steps=1, segment=3),
                  backward=False)
    assert seen[0] == [[0, 1, 2], [0, 1, 2]]  # without start steps, every row counts from 0


@pytest.mark.parametrize("tokens", ["state", "state+action"])
def test_tokens_outside_the_set_neither_update_nor_read(tokens: str) -> None:
    registers, chunk = 2, 3
    index = token_indices(tokens, registers, chunk)
    assert index == ([2] if tokens == "state" else [2, 3, 4, 5])
    net = layer(n_tokens=registers + 1 + chunk, index=index)
    b, t = 2, 4
    x = torch.randn(b, t, registers + 1 + chunk, 8)
    other = [i for i in range(registers + 1 + chunk) if i not in index]
    with torch.no_grad():
        out, end = net(x, net.initial_state(b), starts(b, t))
        y = x.clone()
        y[:, :, other] = torch.randn(b, t, len(other), 8)
        out2, end2 = net(y, net.initial_state(b), starts(b, t))
    assert torch.all(out[:, :, other] == 0)
    assert out[:, :, index].abs().max() > 0
    assert torch.allclose(out, out2) and close(end, end2, 0.0)


def test_the_state_size_does_not_grow_with_time() -> None:
    net = layer().eval()
    with torch.inference_mode():
        _, one = net(torch.randn(1, 1, 4, 8), net.initial_state(1), starts(1, 1))
        state = net.initial_state(1)
        for c in range(8):
            out, state = net(torch.randn(1, 1024, 4, 8), state, starts(1, 1024) & (c == 0))
    assert int(state["pos"]) == 8192 and torch.isfinite(out).all()
    assert state_numel(state) == state_numel(one)
    assert {k: v.shape for k, v in state.items()} == {k: v.shape for k, v in one.items()}


# --------------------------------------------------------- single-step init
def _single_step(tmp: Path, registers: int) -> tuple[PolicyModel, ModelConfig]:
    cfg = ModelConfig(**{**SMALL, "registers": registers})
    torch.manual_seed(3)
    model = PolicyModel(cfg).eval()
    save_checkpoint(tmp, model, PolicySpec(name="single_step", model=cfg))
    return model, cfg


def test_init_from_single_step_preserves_its_behaviour(tmp_path: Path) -> None:
    single, cfg = _single_step(tmp_path, registers=2)
    model = PolicyModel(dataclasses.replace(cfg, temporal=temporal_name()), ttt_factory).eval()
    left = init_from_single_step(model, tmp_path)
    assert left and all("temporal" in k or k.endswith("alpha") for k in left)
    b = 2
    obs = fake_obs(b, 4, cfg, seed=5)
    noise = torch.randn(4, b, cfg.chunk, 16, generator=torch.Generator().manual_seed(6))

    def rollout(m: PolicyModel) -> torch.Tensor:
        states, chunks = m.initial_state(b), []
        for i in range(4):
            chunk, states = m.sample({k: v[:, i:i + 1] for k, v in obs.items()}, states,
                                     torch.full((b, 1), i == 0), noise=noise[i])
            chunks.append(chunk)
        return torch.stack(chunks)

    reference = rollout(single)
    gates = [p for k, p in model.named_parameters() if k.endswith(".alpha")]
    assert len(gates) == cfg.n_blocks and all(bool(torch.all(p == GATE_INIT)) for p in gates)
    near = (rollout(model) - reference).abs().max()
    assert 0 < near < 1e-2
    set_gates(model, 0.0)
    assert (rollout(model) - reference).abs().max() < 1e-6


def test_init_from_single_step_refuses_a_different_config(tmp_path: Path) -> None:
    _single_step(tmp_path, registers=0)
    model = PolicyModel(ModelConfig(**SMALL, temporal=temporal_name()), ttt_factory)
    with pytest.raises(ConfigError, match=r"Got registers=0 in the checkpoint and 2 here"):
        init_from_single_step(model, tmp_path)
    with pytest.raises(ConfigError, match="not a checkpoint"):
        init_from_single_step(model, tmp_path / "missing")


# ------------------------------------------------------------------ policy
def _drive(policy: LearnedPolicy, env: object, steps: int, seed: int = 0) -> np.ndarray:
    obs, _ = env.reset(seed=seed)  # type: ignore[attr-defined]
    actions = []
    for _ in range(steps):
        action = policy.act(batch_obs(obs))
        assert action.shape == (1, 16) and np.all(np.abs(action) <= 1)
        actions.append(action)
        obs, *_ = env.step(action[0])  # type: ignore[attr-defined]
    return np.concatenate(actions)


def test_make_acts_and_a_checkpoint_keeps_the_layer_options(tmp_path: Path) -> None:
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    options: dict[str, Any] = {"model": SMALL, "fast_model": "linear", "tokens": "state+action"}
    trained = make(env, seed=0, **options)
    assert trained.metadata.name == "robottt" and trained.context_length == 64
    set_gates(trained.model, 0.5)
    save_checkpoint(tmp_path, trained.model, trained.spec)
    loaded = make(checkpoint=tmp_path, seed=7)
    ttt = loaded.model.blocks[0].temporal
    assert isinstance(ttt, TTTLayer) and ttt.fast_model == "linear"
    assert ttt.token_index.tolist() == [2, 3, 4, 5]
    fresh = make(env, seed=7, **options)
    fresh.model.load_state_dict(trained.model.state_dict())
    assert np.array_equal(_drive(loaded, env, 6), _drive(fresh, env, 6))
    with pytest.raises(ConfigError, match="holds 'linear'"):
        make(checkpoint=tmp_path, fast_model="mlp")
    env.close()


def test_the_commit_rules_act_alike_and_commit_differently() -> None:
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    policies = {c: make(env, seed=1, model=SMALL, commit=c) for c in COMMITS}
    first = {c: _drive(p, env, 3)[0] for c, p in policies.items()}
    assert all(np.array_equal(first["noise"], a) for a in first.values())  # same W0 and noise
    w1 = {c: p.states[0]["w1"] for c, p in policies.items()}
    for x, y in itertools.combinations(COMMITS, 2):
        assert not torch.equal(w1[x], w1[y]), (x, y)
    assert int(policies["noise"].states[0]["pos"][0]) == 3
    env.close()


def test_the_noise_commit_remembers_nothing_of_the_chosen_chunk() -> None:
    """Changing the action read-out changes the chunk the policy picks at the
    first step; the state committed from pure noise stays the same there, the
    clean commit's does not."""
    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    for commit, same in (("noise", True), ("clean", False)):
        a, b = (make(env, seed=1, model=SMALL, commit=commit) for _ in range(2))
        with torch.no_grad():
            b.model.action_out.bias += 0.5
        acts_a, acts_b = _drive(a, env, 1), _drive(b, env, 1)
        assert not np.array_equal(acts_a[0], acts_b[0])
        assert torch.equal(a.states[0]["w1"], b.states[0]["w1"]) == same, commit
    env.close()


def test_make_starts_from_a_single_step_checkpoint(tmp_path: Path) -> None:
    from ltbench.baselines.single_step import make as single_step

    env = ltbench.make("ltbench/Relay-v0", control_hz=5)
    single = single_step(env, seed=0, model=SMALL, registers=SMALL["registers"])
    save_checkpoint(tmp_path, single.model, single.spec)
    policy = make(env, seed=0, model=SMALL, init=tmp_path)
    shared = single.model.state_dict()
    for key, value in policy.model.state_dict().items():
        if key in shared:
            assert torch.equal(value, shared[key]), key
    assert "single_step" in policy.spec.trained_on
    _drive(policy, env, 2)
    env.close()


def test_the_scan_keeps_no_reference_to_the_weights_it_returns() -> None:
    """A saved tensor that is also an output is a cycle autograd never frees."""
    import gc
    import weakref

    net = layer()
    out, state = net(torch.randn(2, 5, 4, 8, requires_grad=True), net.initial_state(2),
                     starts(2, 5))
    w1 = state["w1"]
    ref = weakref.ref(w1 if w1._base is None else w1._base)
    out.sum().backward()
    del out, state, w1
    gc.collect()
    assert ref() is None

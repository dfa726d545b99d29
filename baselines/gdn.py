"""Gated DeltaNet (GDN): a linear-recurrent temporal layer across timesteps.

The GDN policy is the shared DiT head (DESIGN 6) with this layer after the
attention of every block and 16 register tokens per timestep. Its inference
state has the same size at timestep 1 and at timestep 8192.

The gated delta rule, per head, with a state ``S`` of shape (d_k, d_v) and,
for each token written, a decay ``alpha = exp(g)`` and a write strength
``beta``::

    S <- alpha * S
    u  = beta * (v - S^T k)        # the delta rule: correct what S recalls for k
    S <- S + k u^T
    o  = S^T q / sqrt(d_k)         # a read

with ``g = -exp(A_log) * softplus(W_a x + dt_bias)``, ``beta = sigmoid(W_b x)``,
q and k L2-normalised. Around the rule: a pre-norm (LayerNorm, since the DiT
block hands the layer its residual stream), linear q, k, v projections, a
causal depthwise convolution (kernel 4) followed by SiLU, and the gated output
``RMSNorm(o) * silu(W_gate x)`` before the output projection.

How one timestep's L tokens (registers, proprio, action tokens) are handled:
the T x L tokens form one stream, timestep by timestep, in the DiT's token
order. Each timestep's L tokens are first all written into ``S``, one delta
step per token (each with its own alpha and beta), and only then read by the
timestep's L queries: *update then apply*, as in RoboTTT. So timestep t's
outputs depend on every token of timesteps <= t, and on nothing later; one
state per head serves all token positions, and its size does not depend on T.

The short convolution runs along the *time* axis, separately for each token
position l (weights shared across positions): its input at (t, l) mixes the
projections at (t - 3 .. t, l). Its state, the last three timesteps'
projections (B, 3, L, C), is carried across segments and steps with ``S``.

``episode_start[b, t]`` resets both to their initial value (zeros) before
timestep t: convolution taps and delta-rule terms that would reach across the
reset are masked out, so a reset inside a chunk is exact.

Two forms of the rule, which agree (tests: 1e-5 in float32, 1e-10 in float64):

- ``recurrent``: the definition above, one token at a time (the reference);
- ``chunk`` (the default, used for training and for inference): chunks of
  whole timesteps (about ``chunk_tokens`` tokens each). Within a chunk the
  writes are solved at once with the WY/UT form: with cumulative log-decays
  ``G``, the pseudo-values ``U`` solve the unit lower-triangular system
  ``(I + A) U = diag(beta) (V - diag(exp G) K S0)``,
  ``A_ij = beta_i exp(G_i - G_j) k_i.k_j`` for j < i in the same episode; each
  query reads the state at the end of its timestep; the state is carried to
  the next chunk with the chunk-end decay. Everything but the incoming
  state ``S0`` is solved for all chunks at once; the outputs and the next
  state are linear in ``S0``, so the loop over chunks is one
  ``(d_k x d_k) @ (d_k x d_v)`` product each. With chunks of one timestep
  (:func:`gated_delta_steps`; the default from 9 to 16 tokens a timestep)
  each query reads the state at its own chunk's end, so only the state's
  move ``S_t = T_t S_{t-1} + C_t`` is solved, by one triangular solve with
  ``d_k`` right-hand sides (:class:`_StepCarry`).

Chunk size: work within a chunk grows with its square, the loop with the
number of chunks. One training step of the GDN policy at tiny (2 blocks,
B 4 x T 64 timesteps of 9 tokens) took 218 ms with chunks of 7 timesteps
(63 tokens) and the loop doing the products, 130 ms with the loop reduced
as above, 3 timesteps (27 tokens) a chunk and the input projections as one
product (53 ms without temporal layers; one run, interleaved). Chunks of
one timestep, each piece's backward written out where autograd spent most
(the time convolution, q/k/v's SiLU, norms and layout, the state's move
and its loop) and time-major tensors for the rule cut that step by a
fifth: 148 ms against 181 ms, single_step with the same 4 registers 80 ms,
so 0.55 of its throughput against 0.44 (one run, interleaved, CPU time,
one thread; the machine loaded by a training sweep, which slows every
figure here by up to half against the ones above). ``ltbench train`` at
tiny (2,400 steps, context 64) then took 6.5 CPU minutes (13.8 on the
clock, beside the sweep); its held-out chunk error (0.14 of the mean
action's) and probe (80 of 80) stayed where they were.

Parameter matching: :func:`ttt_layer_parameter_count` is the size of the
RoboTTT layer of one block; :func:`gdn_layer`, the policy's factory, picks the
key head width whose :func:`gdn_parameter_count` is closest to it (within 5%).
"""

from __future__ import annotations

import math
import statistics
import time
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from ltbench.core.errors import ConfigError
from ltbench.learning.learned import LearnedPolicy, build_policy
from ltbench.learning.model import DEFAULT_COMMIT, ModelConfig

CONV_SIZE = 4
CHUNK_TOKENS = 16
"""Tokens per chunk of the chunked form, rounded down to whole timesteps."""
FORMS = ("chunk", "recurrent")
DEFAULT_REGISTERS = 16
EXPAND_V = 2.0
MATCH_TOLERANCE = 0.05
NORM_EPS = 1e-5

State = dict[str, Tensor]
"""``{"S": (B, H, d_k, d_v), "conv": (B, CONV_SIZE - 1, L, C)}``."""


# --------------------------------------------------------------- sizes
def ttt_layer_parameter_count(d_model: int, n_heads: int) -> int:
    """Parameters of one RoboTTT temporal layer, the size GDN is matched to.

    With head width ``hd = d_model / n_heads``: Q, K, V and output projections
    (``4 d^2``, no biases); the learned initial fast weights of a per-head
    two-layer GeLU MLP with hidden width ``4 hd`` (``W1`` hd x 4hd, ``b1``,
    ``W2`` 4hd x hd, ``b2``: ``8 hd^2 + 5 hd`` per head); and the per-token
    inner learning-rate projection ``d -> n_heads`` with bias.
    """
    if d_model % n_heads:
        raise ConfigError(f"Got {d_model} for `d_model` and {n_heads} for `n_heads`; "
                          "need d_model divisible by n_heads")
    hd = d_model // n_heads
    projections = 4 * d_model * d_model
    fast_weights = n_heads * (hd * 4 * hd + 4 * hd + 4 * hd * hd + hd)
    inner_lr = d_model * n_heads + n_heads
    return projections + fast_weights + inner_lr


def gdn_parameter_count(d_model: int, n_heads: int, head_k_dim: int, head_v_dim: int,
                        conv_size: int = CONV_SIZE) -> int:
    """Parameters of :class:`GatedDeltaNet` with these widths (no biases but the norm's)."""
    kd, vd = n_heads * head_k_dim, n_heads * head_v_dim
    pre_norm = 2 * d_model
    projections = d_model * (2 * kd + 2 * vd) + vd * d_model  # q, k, v, gate; out
    gates = 2 * d_model * n_heads + 2 * n_heads  # a, b projections; A_log, dt_bias
    conv = conv_size * (2 * kd + vd)
    return pre_norm + projections + gates + conv + head_v_dim


def match_head_k_dim(d_model: int, n_heads: int, target: int, expand_v: float = EXPAND_V,
                     conv_size: int = CONV_SIZE) -> int:
    """The key head width whose layer size is closest to ``target`` (within 5%)."""
    def count(dk: int) -> int:
        return gdn_parameter_count(d_model, n_heads, dk, _v_dim(dk, expand_v), conv_size)

    best = min(range(1, 4 * d_model + 1), key=lambda dk: abs(count(dk) - target))
    err = abs(count(best) - target) / target
    if err > MATCH_TOLERANCE:
        raise ConfigError(
            f"Got {target} for `match_params_to`; the closest GDN (d_model={d_model}, "
            f"n_heads={n_heads}, expand_v={expand_v}) has {count(best)} parameters, "
            f"{100 * err:.1f}% off; need within {100 * MATCH_TOLERANCE:.0f}%"
        )
    return best


def _v_dim(head_k_dim: int, expand_v: float) -> int:
    return max(1, round(head_k_dim * expand_v))


# ------------------------------------------------------- the gated delta rule
def gated_delta_recurrent(q: Tensor, k: Tensor, v: Tensor, g: Tensor, beta: Tensor,
                          episode_start: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """The rule one token at a time; each timestep's queries read after its writes.

    q, k (B, T, L, H, dk); v (B, T, L, H, dv); g, beta (B, T, L, H);
    episode_start (B, T); s (B, H, dk, dv). Returns o (B, T, L, H, dv), s.
    q carries the 1/sqrt(dk) scale already.
    """
    outs = []
    for t in range(q.shape[1]):
        s = s * (~episode_start[:, t]).to(s.dtype)[:, None, None, None]
        for i in range(q.shape[2]):
            s = s * g[:, t, i].exp()[..., None, None]
            kt = k[:, t, i]  # (B, H, dk)
            recalled = torch.einsum("bhk,bhkv->bhv", kt, s)
            u = beta[:, t, i, :, None] * (v[:, t, i] - recalled)  # (B, H, dv)
            s = s + kt[..., :, None] * u[..., None, :]
        outs.append(torch.einsum("blhk,bhkv->blhv", q[:, t], s))
    return torch.stack(outs, 1), s


def gated_delta_chunked(q: Tensor, k: Tensor, v: Tensor, g: Tensor, beta: Tensor,
                        episode_start: Tensor, s: Tensor, chunk: int,
                        ) -> tuple[Tensor, Tensor]:
    """The same rule over chunks of ``chunk`` timesteps (same arguments and result).

    Within a chunk everything but the incoming state is solved at once; the
    state's part is linear in it, so the loop over chunks only carries the
    state, one ``(d_k x d_k) @ (d_k x d_v)`` product per chunk, and the
    outputs read it afterwards, all chunks at once.
    """
    if chunk == 1:
        return gated_delta_steps(q, k, v, g, beta, episode_start, s)
    b, t, tok, h, dk = q.shape
    dv = v.shape[-1]
    n = -(-t // chunk)
    pad = n * chunk - t
    if pad:
        q, k, v, g, beta = (F.pad(z, (0, 0) * (z.dim() - 2) + (0, pad))
                            for z in (q, k, v, g, beta))
        episode_start = F.pad(episode_start, (0, pad))
    m = chunk * tok

    def blocks(z: Tensor) -> Tensor:  # (B, n*chunk, L, H, ...) -> (B, H, n, M, ...)
        return z.reshape(b, n, m, h, *z.shape[4:]).movedim(3, 1).contiguous()

    qc, kc, vc, gc, bc = (blocks(z) for z in (q, k, v, g, beta))
    idx = torch.arange(m, device=q.device)
    step = idx // tok  # timestep of each token within its chunk
    ends = torch.arange(chunk, device=q.device) * tok + tok - 1  # each timestep's last token
    # episode segment of each timestep and token within its chunk, (B, 1, n, C | M)
    seg_t = episode_start.reshape(b, n, chunk).long().cumsum(-1)[:, None]
    seg = seg_t[..., step]
    big_g = gc.cumsum(-1)  # (B, H, n, M) cumulative log-decay
    first = (seg == 0).to(q.dtype)  # tokens still in the episode of the incoming state
    # the writes: (I + A) [U | W] = [beta V | beta exp(G) K], u = U - W S0, with
    # A_ij = beta_i k_i.k_j exp(G_i - G_j) for j < i in the same episode
    apart = (seg[..., :, None] != seg[..., None, :]) | (idx[:, None] <= idx[None, :])
    a = ((bc[..., None] * kc) @ kc.transpose(-1, -2)) * (
        big_g[..., :, None] - big_g[..., None, :]).masked_fill(apart, -math.inf).exp()
    rhs = torch.cat([bc[..., None] * vc, (bc * big_g.exp() * first)[..., None] * kc], -1)
    # unitriangular: the solve reads only A's strict lower part, so I + A is I implied
    sol = torch.linalg.solve_triangular(a, rhs, upper=False, unitriangular=True)
    # the reads: each timestep's queries see the state after its last write,
    # the decay from there back to each write (B, H, n, C, M)
    g_end = big_g[..., ends]
    unseen = (seg_t[..., :, None] != seg[..., None, :]) | (idx[None, :] > ends[:, None])
    decay = (g_end[..., :, None] - big_g[..., None, :]).masked_fill(unseen, -math.inf).exp()
    read = ((qc @ kc.transpose(-1, -2)).view(b, h, n, chunk, tok, m)
            * decay[..., :, None, :]).view(b, h, n, m, m)
    # o = read @ u + q_state @ S0 = read @ U + (q_state - read @ W) @ S0
    o_intra, read_w = (read @ sol).split([dv, dk], -1)
    q_eff = (first * g_end[..., step].exp())[..., None] * qc - read_w  # (B, H, n, M, dk)
    # the carry to the next chunk: S1 = s_decay S0 + K_carry u = T S0 + K_carry U
    g_last, seg_last = big_g[..., -1:], seg[..., -1:]
    k_carry = ((g_last - big_g).masked_fill(seg != seg_last, -math.inf).exp()[..., None]
               * kc).transpose(-1, -2)  # (B, H, n, dk, M)
    carry_u, carry_w = (k_carry @ sol).split([dv, dk], -1)
    s_decay = ((seg_last == 0) * g_last.exp())[..., None]  # (B, H, n, 1, 1)
    trans = s_decay * torch.eye(dk, dtype=q.dtype, device=q.device) - carry_w
    flat_s = s.reshape(b * h, dk, dv)
    before = []
    for tr, cu in zip(trans.flatten(0, 1).unbind(1), carry_u.flatten(0, 1).unbind(1),
                      strict=True):
        before.append(flat_s)
        flat_s = torch.baddbmm(cu, tr, flat_s)
    s_in = torch.stack(before, 1).view(b, h, n, dk, dv)  # the state entering each chunk
    o = (o_intra + q_eff @ s_in).movedim(1, 3).reshape(b, n * chunk, tok, h, dv)
    return o[:, :t], flat_s.view(b, h, dk, dv)


def gated_delta_steps(q: Tensor, k: Tensor, v: Tensor, g: Tensor, beta: Tensor,
                      episode_start: Tensor, s: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`gated_delta_chunked` with chunks of one timestep (same arguments
    and result): its queries read the state at its end, ``o_t = Q_t S_t``,
    so only the state's update is solved (:class:`_StepCarry`), not each
    write."""
    q, k, v = (z.permute(1, 0, 3, 2, 4) for z in (q, k, v))  # (T, B, H, L, d)
    return _steps(q, k, v, g, beta, episode_start, s)


def _steps(q: Tensor, k: Tensor, v: Tensor, g: Tensor, beta: Tensor, episode_start: Tensor,
           s: Tensor) -> tuple[Tensor, Tensor]:
    """:func:`gated_delta_steps` with q, k, v time-major, (T, B, H, L, d):
    the loop over timesteps (:class:`_StateScan`) reads contiguous blocks."""
    t, b, h, tok, dk = q.shape
    dv = v.shape[-1]
    n = t * b * h
    qc, kc, vc = (z.reshape(n, tok, -1) for z in (q, k, v))
    big_g = g.permute(1, 0, 3, 2).cumsum(-1).reshape(n, tok)  # (T B H, L)
    keep = (~episode_start).t().to(q.dtype)[:, :, None].expand(t, b, h).reshape(n)
    trans, carry = _StepCarry.apply(kc, vc, big_g, beta.permute(1, 0, 3, 2).reshape(n, tok),
                                    keep)
    ends = _StateScan.apply(trans.view(t, b * h, dk, dk), carry.view(t, b * h, dk, dv),
                            s.reshape(b * h, dk, dv))  # (T, B H, dk, dv): S_t
    o = torch.bmm(qc, ends.view(n, dk, dv)).view(t, b, h, tok, dv)
    return o.permute(1, 0, 3, 2, 4), ends[-1].view(b, h, dk, dv)  # o (B, T, L, H, dv), a view


class _StepCarry(torch.autograd.Function):
    """A timestep's move of the state, ``S_t = T_t S_{t-1} + C_t``, from its
    keys k (N, L, dk), values v (N, L, dv), cumulative log-decays G and write
    strengths beta (N, L) and ``keep`` (N; 0 where the timestep starts an
    episode): trans (N, dk, dk), carry (N, dk, dv). Its backward is written
    out: two thirds of autograd's ops through the same forward, the training
    step 5 % faster.

    The writes ``[U | W]`` solve ``(I + A) [U | W] = [beta V | beta exp(G) K]``
    with ``A_ij = beta_i exp(G_i - G_j) k_i.k_j`` for j < i (as in the chunked
    form; an episode start resets at a timestep's first token, so ``A`` needs
    no episode mask), and ``S_t = keep (exp(G_L) S_{t-1} - K_c^T W S_{t-1}) +
    K_c^T U`` with ``K_c = exp(G_L - G) K``. Only ``K_c^T (I + A)^-1`` enters:
    ``Y = beta (I + A)^-T K_c`` solves ``(I + A') Y = beta exp(G_L - G) K``
    with the strictly upper ``A'_ij = beta_i exp(G_j - G_i) k_i.k_j`` (d_k
    right-hand sides, not d_k + d_v); then ``C = Y^T V`` and ``K_c^T W =
    Y^T (exp(G) K)``.
    """

    @staticmethod
    def forward(ctx: Any, k: Tensor, v: Tensor, big_g: Tensor, beta: Tensor, keep: Tensor,
                ) -> tuple[Tensor, Tensor]:
        tok, dk = k.shape[1], k.shape[2]
        upper = torch.ones(tok, tok, dtype=torch.bool, device=k.device).triu(1)  # j > i
        decay = (big_g[:, None, :] - big_g[:, :, None]).masked_fill_(~upper, -math.inf).exp_()
        kd = torch.bmm(k, k.mT).mul_(decay)
        a = beta[..., None] * kd
        fade = (big_g[:, -1:] - big_g).exp_()  # exp(G_L - G)
        y = torch.linalg.solve_triangular(a, (beta * fade)[..., None] * k, upper=True,
                                          unitriangular=True)
        grow = big_g.exp()
        gk = grow[..., None] * k
        carry = torch.bmm(y.mT, v)  # (N, dk, dv)
        trans = torch.diag_embed((keep * grow[:, -1])[:, None].expand(-1, dk)) \
            .sub_(torch.bmm(y.mT, gk).mul_(keep[:, None, None]))
        ctx.save_for_backward(k, v, beta, keep, decay, kd, a, fade, y, grow, gk)
        return trans, carry

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, d_trans: Tensor, d_carry: Tensor) -> tuple[Tensor | None, ...]:
        k, v, beta, keep, decay, kd, a, fade, y, grow, gk = ctx.saved_tensors
        d_cw = d_trans * keep[:, None, None].neg()  # d(Y^T gk)
        d_last = keep * d_trans.diagonal(dim1=-2, dim2=-1).sum(-1)  # d exp(G_L)
        d_y = torch.bmm(v, d_carry.mT).baddbmm_(gk, d_cw.mT)
        d_gk = torch.bmm(y, d_cw)
        d_grow = (d_gk * k).sum(-1)
        d_k = d_gk.mul_(grow[..., None])
        d_rhs = torch.linalg.solve_triangular(a.mT, d_y, upper=False, unitriangular=True)
        d_a = torch.bmm(d_rhs, y.mT)  # -dA (only the strict upper part is read)
        bf = beta * fade
        d_k.addcmul_(bf[..., None], d_rhs)
        d_bf = (d_rhs * k).sum(-1)
        d_kd = beta[..., None] * d_a  # -dKD
        d_beta = d_bf * fade - (d_a * kd).sum(-1)
        m = d_kd * kd  # -d(decay) decay
        d_kk = d_kd.mul_(decay)  # -dKK
        d_k.baddbmm_(d_kk + d_kk.mT, k, alpha=-1)
        fd = d_bf * bf  # d(fade) fade
        d_g = m.sum(-1) - m.sum(-2) - fd + d_grow * grow
        d_g[:, -1] += fd.sum(-1) + d_last * grow[:, -1]
        return d_k, torch.bmm(y, d_carry), d_g, d_beta, None


class _StateScan(torch.autograd.Function):
    """``S_t = T_t S_{t-1} + C_t`` for t = 0 .. T-1 from ``S_{-1}``: trans
    (T, R, d, d), carry (T, R, d, e), s (R, d, e) -> every S_t (T, R, d, e).
    The backward is one product a timestep, ``L_t = dS_t + T_{t+1}^T
    L_{t+1}`` (then ``dC = L``, ``dT_t = L_t S_{t-1}^T`` for all t at once),
    where autograd through a loop of ``baddbmm`` spent three products, the
    unbinding and the restacking on each."""

    @staticmethod
    def forward(ctx: Any, trans: Tensor, carry: Tensor, s: Tensor) -> Tensor:
        states = carry.new_empty(carry.shape[0] + 1, *carry.shape[1:])  # S_{-1} .. S_{T-1}
        states[0] = s
        for i in range(carry.shape[0]):
            torch.baddbmm(carry[i], trans[i], states[i], out=states[i + 1])
        ctx.save_for_backward(trans, states)
        return states[1:]

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        trans, states = ctx.saved_tensors
        lam = torch.empty_like(grad)
        lam[-1] = grad[-1]
        for i in range(grad.shape[0] - 2, -1, -1):
            torch.baddbmm(grad[i], trans[i + 1].mT, lam[i + 1], out=lam[i])
        d_trans = lam @ states[:-1].mT
        return d_trans, lam, trans[0].mT @ lam[0]


def causal_time_conv(x: Tensor, state: Tensor, weight: Tensor, episode_start: Tensor,
                     ) -> tuple[Tensor, Tensor]:
    """Depthwise causal convolution along time, per token position, reset-aware.

    x (B, T, L, C); state (B, K-1, L, C), the previous timesteps' inputs;
    weight (C, K), the last tap on the current timestep. Taps reaching back
    across an episode start read zeros. Returns (B, T, L, C) and the new state.
    Without a reset after the first timestep (every training batch), the
    taps need no masks: a reset at the first one only zeroes the state.
    """
    size = weight.shape[1]
    b, t = x.shape[:2]
    if not bool(episode_start[:, 1:].any()):
        state = state * (~episode_start[:, 0]).to(x.dtype)[:, None, None, None]
        tail = x[:, t - size + 1:].clone() if t >= size - 1 else torch.cat([state, x], 1)[:, t:]
        return _TimeConv.apply(x, state, weight), tail
    padded = torch.cat([state, x], 1)
    ids = torch.cat([torch.zeros(b, size - 1, dtype=torch.long, device=x.device),
                     episode_start.long().cumsum(1)], 1)  # (B, K-1+T) episode index
    out = x * weight[:, -1]
    for lag in range(1, size):
        lo = size - 1 - lag
        same = (ids[:, lo:lo + t] == ids[:, size - 1:]).to(x.dtype)[..., None, None]
        out = out + padded[:, lo:lo + t] * same * weight[:, lo]
    keep = (ids[:, t:] == ids[:, -1:]).to(x.dtype)[..., None, None]
    return out, padded[:, t:] * keep


class _TimeConv(torch.autograd.Function):
    """The taps of :func:`causal_time_conv` without resets, its backward
    written out: x (B, T, L, C), state (B, K-1, L, C), weight (C, K) ->
    (B, T, L, C). Autograd through the taps of a padded copy spent its time
    on the copy, the zero-filled gradients of its slices and taps read at a
    stride (6.4 of the layer's 48 ms forward and backward at tiny; 4.0 ms
    here): every tap adds into one output in place, and the backward is one
    pass a tap for the input and a product and sum a tap for the weight."""

    @staticmethod
    def forward(ctx: Any, x: Tensor, state: Tensor, weight: Tensor) -> Tensor:
        size, t = weight.shape[1], x.shape[1]
        taps = weight.t().contiguous()  # (K, C): a strided tap is 5 times slower to broadcast
        out = x * taps[-1]
        for lag in range(1, size):  # out[:, s] += w[lo] * input at s - lag, lo = K-1-lag
            lo, n = size - 1 - lag, min(lag, t)
            out[:, :n].addcmul_(state[:, lo:lo + n], taps[lo])
            if t > lag:
                out[:, lag:].addcmul_(x[:, :t - lag], taps[lo])
        ctx.save_for_backward(x, state, taps)
        return out

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad: Tensor) -> tuple[Tensor | None, ...]:
        x, state, taps = ctx.saved_tensors
        size, t = taps.shape[0], x.shape[1]
        d_x = grad * taps[-1] if ctx.needs_input_grad[0] else None
        d_state = torch.zeros_like(state) if ctx.needs_input_grad[1] else None
        d_taps = [(grad * x).sum((0, 1, 2))]
        for lag in range(1, size):
            lo, n = size - 1 - lag, min(lag, t)
            d_tap = (grad[:, :n] * state[:, lo:lo + n]).sum((0, 1, 2))
            if t > lag:
                d_tap += (grad[:, lag:] * x[:, :t - lag]).sum((0, 1, 2))
                if d_x is not None:
                    d_x[:, :t - lag].addcmul_(grad[:, lag:], taps[lo])
            if d_state is not None:
                d_state[:, lo:lo + n].addcmul_(grad[:, :n], taps[lo])
            d_taps.append(d_tap)
        d_weight = torch.stack(d_taps[::-1], 1) if ctx.needs_input_grad[2] else None
        return d_x, d_state, d_weight


class _QKV(torch.autograd.Function):
    """SiLU of the convolved q, k, v (B, T, L, C), q and k L2-normalised per
    head (q scaled by ``scale``), each written time-major, (T, B, H, L, d),
    as the rule reads them; the backward written out (the training step 4.5 %
    faster than autograd through ``F.silu``, the split, :func:`l2_normalise`
    and the copies to the rule's layout), ``silu'(y) = s + silu(y) (1 - s)``
    from the saved ``s`` (aten's backward computes the sigmoid again)."""

    @staticmethod
    def forward(ctx: Any, y: Tensor, heads: int, dk: int, dv: int, scale: float,
                eps: float = 1e-12) -> tuple[Tensor, Tensor, Tensor]:
        b, t, tok, _ = y.shape
        s = torch.sigmoid(y)
        a = y * s
        parts = a.split([heads * dk, heads * dk, heads * dv], -1)
        outs, norms = [], []
        for part, width, sc in zip(parts, (dk, dk, dv), (scale, 1.0, None), strict=True):
            z = part.view(b, t, tok, heads, width)
            out = y.new_empty(t, b, heads, tok, width)
            if sc is None:
                out.copy_(z.permute(1, 0, 3, 2, 4))
            else:
                sq = (z * z).sum(-1, keepdim=True)
                r = sq.clamp_min(eps * eps).rsqrt_().mul_(sc)
                torch.mul(z.permute(1, 0, 3, 2, 4), r.permute(1, 0, 3, 2, 4), out=out)
                norms += [sq, r]
            outs.append(out)
        ctx.save_for_backward(s, a, *norms)
        ctx.sizes, ctx.eps = (heads, dk, dv), eps
        return outs[0], outs[1], outs[2]

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, *grads: Tensor) -> tuple[Tensor | None, ...]:
        s, a, sq_q, r_q, sq_k, r_k = ctx.saved_tensors
        heads, dk, dv = ctx.sizes
        b, t, tok, _ = a.shape
        d_a = torch.empty_like(a)
        parts = zip(a.split([heads * dk, heads * dk, heads * dv], -1),
                    d_a.split([heads * dk, heads * dk, heads * dv], -1), grads,
                    (dk, dk, dv), ((sq_q, r_q), (sq_k, r_k), None), strict=True)
        for part, d_part, grad, width, norm in parts:
            g = grad.permute(1, 0, 3, 2, 4)  # (B, T, L, H, width), strided
            d_z = d_part.view(b, t, tok, heads, width)
            if norm is None:
                d_z.copy_(g)
                continue
            z, (sq, r) = part.view(b, t, tok, heads, width), norm
            # out = z r, r = scale / |z| (constant where the clamp holds)
            coef = ((g * z).sum(-1, keepdim=True) * r / sq).masked_fill_(
                sq < ctx.eps * ctx.eps, 0.0)
            torch.addcmul(g * r, z, coef, value=-1, out=d_z)
        return d_a.mul_(torch.addcmul(s, a, 1.0 - s)), None, None, None, None, None


def l2_normalise(x: Tensor, scale: float = 1.0, eps: float = 1e-12) -> Tensor:
    """``scale * F.normalize(x, dim=-1, eps=eps)``, the scale on the norms."""
    return x * (x * x).sum(-1, keepdim=True).clamp_min(eps * eps).rsqrt().mul(scale)


# ------------------------------------------------------------------ the layer
class GatedDeltaNet(nn.Module):
    """The temporal layer (``ltbench.learning.model.TemporalLayer``):
    (B, T, L, D) -> (B, T, L, D)."""

    def __init__(self, d_model: int, n_heads: int, tokens: int, head_k_dim: int | None = None,
                 expand_v: float = EXPAND_V, conv_size: int = CONV_SIZE,
                 chunk_tokens: int = CHUNK_TOKENS, form: str = "chunk") -> None:
        super().__init__()
        if form not in FORMS:
            raise ConfigError(f"form must be one of {FORMS}, got {form!r}")
        for name, value in (("tokens", tokens), ("conv_size", conv_size),
                            ("chunk_tokens", chunk_tokens), ("n_heads", n_heads)):
            if value < 1:
                raise ConfigError(f"Got {value} for `{name}`; need >= 1")
        dk = head_k_dim if head_k_dim is not None else d_model // n_heads
        dv = _v_dim(dk, expand_v)
        self.n_heads, self.tokens, self.head_k_dim, self.head_v_dim = n_heads, tokens, dk, dv
        self.chunk = max(1, chunk_tokens // tokens)  # timesteps per chunk
        self.form = form
        kd, vd = n_heads * dk, n_heads * dv
        self.norm = nn.LayerNorm(d_model)
        self.q_proj = nn.Linear(d_model, kd, bias=False)
        self.k_proj = nn.Linear(d_model, kd, bias=False)
        self.v_proj = nn.Linear(d_model, vd, bias=False)
        self.conv_weight = nn.Parameter(
            torch.empty(2 * kd + vd, conv_size).uniform_(-1, 1) / math.sqrt(conv_size))
        self.a_proj = nn.Linear(d_model, n_heads, bias=False)
        self.b_proj = nn.Linear(d_model, n_heads, bias=False)
        # decay rate A in [1, 16]; softplus(dt_bias) log-uniform in [0.001, 0.1]
        self.A_log = nn.Parameter(torch.empty(n_heads).uniform_(1, 16).log())
        dt = torch.exp(torch.empty(n_heads).uniform_(math.log(1e-3), math.log(0.1)))
        self.dt_bias = nn.Parameter(dt + torch.log(-torch.expm1(-dt)))
        self.g_proj = nn.Linear(d_model, vd, bias=False)
        self.o_norm = nn.Parameter(torch.ones(dv))
        self.o_proj = nn.Linear(vd, d_model, bias=False)

    @classmethod
    def for_model(cls, cfg: ModelConfig, match_params_to: int | None = None,
                  **kwargs: Any) -> GatedDeltaNet:
        """The layer for a model config; ``match_params_to`` picks the key head
        width whose parameter count is closest to that number."""
        if match_params_to is not None:
            kwargs["head_k_dim"] = match_head_k_dim(
                cfg.d_model, cfg.n_heads, match_params_to,
                kwargs.get("expand_v", EXPAND_V), kwargs.get("conv_size", CONV_SIZE))
        return cls(cfg.d_model, cfg.n_heads, cfg.tokens_per_timestep, **kwargs)

    def initial_state(self, batch: int, device: torch.device | str,
                      start_step: Tensor | None = None) -> State:
        """Zero memory and convolution window (no timestep count: ``start_step``
        changes nothing)."""
        dtype = self.o_norm.dtype
        h, dk, dv = self.n_heads, self.head_k_dim, self.head_v_dim
        return {
            "S": torch.zeros(batch, h, dk, dv, dtype=dtype, device=device),
            "conv": torch.zeros(batch, self.conv_weight.shape[1] - 1, self.tokens,
                                self.conv_weight.shape[0], dtype=dtype, device=device),
        }

    def forward(self, x: Tensor, state: State, episode_start: Tensor) -> tuple[Tensor, State]:
        b, t, tok, _ = x.shape  # (B, T, L, D)
        if tok != self.tokens:
            raise ConfigError(f"GatedDeltaNet built for {self.tokens} tokens per timestep, "
                              f"got {tok}")
        h, dk, dv = self.n_heads, self.head_k_dim, self.head_v_dim
        z = self.norm(x)
        # the six input projections as one product (B, T, L, C + dv h + 2 h)
        weight = torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight,
                            self.g_proj.weight, self.a_proj.weight, self.b_proj.weight])
        qkv, gate, a_in, b_in = F.linear(z, weight).split([2 * h * dk + h * dv, h * dv, h, h],
                                                          -1)
        qkv, conv = causal_time_conv(qkv, state["conv"], self.conv_weight, episode_start)
        # silu, q and k L2-normalised (q by 1 / sqrt(dk)), time-major: (T, B, H, L, d)
        q, k, v = _QKV.apply(qkv, h, dk, dv, 1.0 / math.sqrt(dk))
        beta = torch.sigmoid(b_in)  # (B, T, L, H)
        g = -self.A_log.exp() * F.softplus(a_in + self.dt_bias)  # (B, T, L, H)
        chunk = min(self.chunk, t)
        if self.form == "chunk" and chunk == 1:
            o, s = _steps(q, k, v, g, beta, episode_start, state["S"])
        else:
            q, k, v = (z.permute(1, 0, 3, 2, 4) for z in (q, k, v))  # (B, T, L, H, d)
            if self.form == "chunk":
                o, s = gated_delta_chunked(q, k, v, g, beta, episode_start, state["S"], chunk)
            else:
                o, s = gated_delta_recurrent(q, k, v, g, beta, episode_start, state["S"])
        o = o * torch.rsqrt(o.pow(2).mean(-1, keepdim=True) + NORM_EPS) * self.o_norm
        o = o * F.silu(gate.reshape(b, t, tok, h, dv))  # (B, T, L, H, dv)
        return self.o_proj(o.reshape(b, t, tok, h * dv)), {"S": s, "conv": conv}


def gdn_layer(cfg: ModelConfig) -> GatedDeltaNet:
    """The GDN policy's temporal factory: one layer per DiT block, its size
    matched to the RoboTTT layer of the same width and heads."""
    return GatedDeltaNet.for_model(
        cfg, match_params_to=ttt_layer_parameter_count(cfg.d_model, cfg.n_heads))


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None, model: dict[str, Any] | None = None,
         context_length: int = 64, commit: str = DEFAULT_COMMIT, **_: Any) -> LearnedPolicy:
    """The GDN policy: 16 registers unless ``model`` says otherwise (the tiny preset: 4).
    ``commit`` is the state-commit option of :meth:`ltbench.learning.model.PolicyModel.sample`."""
    config = {"registers": DEFAULT_REGISTERS, **(model or {}), "temporal": "gdn"}
    return build_policy("gdn", env, seed=seed, checkpoint=checkpoint, num_envs=num_envs,
                        config=config, temporal_factory=gdn_layer, context_length=context_length,
                        commit=commit)


# ------------------------------------------------------------ benchmarks
def bench_fast_paths(repeats: int) -> dict[str, Any]:
    """``ltbench bench train``'s figure for GDN (:func:`ltbench.core.registry.policy_hook`):
    the chunked form against the recurrent reference."""
    return {"chunked_vs_recurrent": chunked_vs_recurrent(repeats)}


def chunked_vs_recurrent(repeats: int, batch: int = 2, timesteps: int = 16, seed: int = 0,
                         ) -> dict[str, Any]:
    """One GDN layer (``tiny`` widths), forward and backward, in its chunked
    form against the recurrent reference (same weights, interleaved). The
    recurrent form steps token by token under autograd, so the batch is small."""
    from ltbench.core.presets import preset
    from ltbench.learning.pipeline import model_overrides

    torch.manual_seed(seed)
    cfg = ModelConfig(**model_overrides(preset("tiny"), "gdn"), temporal="gdn")
    layer = gdn_layer(cfg)
    tokens = cfg.tokens_per_timestep
    x = torch.randn(batch, timesteps, tokens, cfg.d_model, requires_grad=True)
    start = torch.zeros(batch, timesteps, dtype=torch.bool)
    start[:, 0] = True
    times: dict[str, list[float]] = {"chunk": [], "recurrent": []}
    for r in range(repeats + 1):
        for form in times:
            layer.form = form
            state = layer.initial_state(batch, "cpu")
            t0 = time.perf_counter()
            out, _ = layer(x, state, start)
            out.square().mean().backward()
            if r:
                times[form].append(time.perf_counter() - t0)
    ms = {f: 1e3 * statistics.median(v) for f, v in times.items()}
    return {"chunk_ms": ms["chunk"], "recurrent_ms": ms["recurrent"],
            "speedup": ms["recurrent"] / ms["chunk"], "batch": batch, "timesteps": timesteps,
            "tokens": tokens, "repeats": repeats, "threads": torch.get_num_threads()}

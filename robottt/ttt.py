"""The RoboTTT temporal layer: test-time training across timesteps (DESIGN 6).

It sits after the attention of each DiT block (:class:`ltbench.learning.model.DiTBlock`
gates its output by ``tanh(alpha)``) and carries *fast weights* from one
timestep to the next. Per timestep t, on the tokens of the chosen token set:

1. ``x_t = LayerNorm(x)``; ``Q_t, K_t, V_t`` are learned linear projections
   of ``x_t``, split into ``n_heads`` heads of width ``hd = d_model / n_heads``;
   RoPE (theta 10000) rotates ``Q_t`` and ``K_t`` by the *timestep index*
   since the episode's start, the same angle for every token of the timestep.
2. **Update**: one gradient step of the fast weights ``W`` on
   ``l_t(W) = sum_n c_n ||f_W(K_n) - V_n||^2`` over the timestep's N tokens,
   with ``c_n = eta_n / (N * hd)`` and the learned per-token, per-head inner
   learning rate ``eta_n = 0.1 * sigmoid(x_n . w_h + b_h)``. So the step is
   ``W_t = W_{t-1} - grad l_t(W_{t-1})``: a token-weighted mean squared error
   (mean over tokens and channels, as ttt-lm's ``/ head_dim`` and mini-batch
   mean) on a base learning rate of 0.1.
3. **Apply**: ``O_t = f_{W_t}(Q_t)`` (update then apply: every query of the
   timestep reads the weights updated on that timestep's keys).
4. Heads are merged, then ``LayerNorm`` and a linear output projection.
   Tokens outside the token set get a zero output.

Fast model (per head, ttt-lm's "residual + layernorm" form):
``f_W(x) = x + LN_h(g_W(x))`` with ``g_W(x) = GELU(x W1 + b1) W2 + b2``
(``W1`` hd x 4hd, ``W2`` 4hd x hd; ``fast_model="mlp"``) or
``g_W(x) = x W1 + b1`` (``W1`` hd x hd; ``fast_model="linear"``, the
TTT-Linear ablation). ``LN_h`` has a learned per-head scale and shift, which
are slow weights (the inner step does not change them). Why this form rather
than the bare MLP: the residual makes ``f`` start near the identity and the
inner LayerNorm keeps its output at unit scale whatever the size of the fast
weights, so the inner step neither vanishes nor explodes over thousands of
updates; it is what ttt-lm and ttt-video-dit (the closest public pattern:
TTT-MLP after each DiT block's attention) use. GELU is the exact (erf) one.

Decisions fixed here (DESIGN 6 fixes the rest):

- The inner gradient is analytic (:func:`inner_grad`, backprop through the
  inner LayerNorm and the GELU MLP written out in torch ops), checked
  against autograd in the tests. In training the outer loss differentiates
  through it (second order, so ``W0``, the projections and the inner
  learning rate all learn); at inference it runs under
  ``torch.inference_mode`` with no graph. That second-order backward is
  written out too (:func:`_scan_backward`), checked against autograd through
  the reference form (:func:`inner_loss`) by gradcheck.
- The state is a dict of tensors, batch first: the fast weights
  ``w1, b1[, w2, b2]`` and ``pos`` (int64, the timestep index the next
  timestep takes). Its size does not depend on elapsed time.
  :meth:`TTTLayer.initial_state` expands the learned ``W0`` (a view, so the
  first segment's loss reaches ``W0``); ``episode_start[b, t]`` resets row b
  to ``W0`` and its position to 0 before timestep t.
- Token sets (the paper's ablation), over one timestep's DiT sequence
  ``[registers (R), proprio (1), actions (H)]`` as
  :meth:`ltbench.learning.model.PolicyModel.velocity` lays it out: ``"state"`` is the
  proprio token alone; ``"state+action"`` adds the H action tokens;
  ``"all"`` adds the R registers (the full model). Only the tokens of the
  set are projected, update the fast weights and are queried; the others
  get zero output (they still reach the layer's output through the next
  block's self-attention).
- The input is layer-normalised inside the layer (the DiT block hands over
  its un-normalised residual stream).
- Training loops over T inside the layer, all B, heads and tokens at once
  per step (one ``bmm`` over the B * n_heads rows); the apply of timestep t
  and the inner step of t + 1 read the same weights and share one pass
  through the fast model. Above ``checkpoint_group`` timesteps (default
  64), each group of that many timesteps is recomputed in the backward
  pass, so only the fast weights at group boundaries are kept instead of
  every ``W_t``; up to 64 (the tiny and small presets' contexts, and any
  TBPTT segment of 64) nothing is recomputed.
- Q, K, V and output projections have no bias (as ttt-lm). Parameters per
  layer: ``4 d^2`` projections, ``n_heads (8 hd^2 + 5 hd)`` of ``W0`` (mlp;
  ``hd^2 + hd`` linear), ``d n_heads + n_heads`` inner learning rate, ``6 d``
  of LayerNorms: 25 540 at d 64, 4 heads (the figure GDN is matched to,
  ``ltbench.baselines.gdn.ttt_layer_parameter_count``, leaves out the norms).
- Initialisation as ttt-lm: ``W0`` matrices normal(0, 0.02), biases zero,
  inner LN scale 1 and shift 0, the learning-rate projection normal(0, 0.02)
  with zero bias (so ``eta`` starts at 0.05).

The layer is serialised through ``ModelConfig.temporal``: ``"ttt-mlp-all"``
etc. (:func:`temporal_name`), read back by :func:`ttt_factory`.

Measured on the 2-core development machine, one torch thread, d 64, 4 heads:
one inference step of the layer (9 tokens) 0.47 / 0.47 / 0.49 ms at context
positions 16 / 1024 / 8192 (ratio 1.04; the layer's own latency helper of
the time; 0.60 / 0.62 / 0.60 before the scan's passes were shared); one inner gradient (33 tokens)
0.22 ms analytic against 0.44 ms autograd (:func:`inner_update_speed`).
One training step of the tiny preset (2 blocks, B 4 x T 64 timesteps of 9
tokens: loss, backward and AdamW) took 650 ms with autograd through the
inner loop and checkpointed groups of 16, 178 ms with the written-out
backward and shared passes, 53 ms without temporal layers (one run,
interleaved); ``ltbench train`` at tiny (1,600 steps) took 5.5 minutes.
With each layer of the fast model one product (its bias a last row), every
pass the same list of ops on whole rows and what is off the recursion done
for all passes at once, a step took 217 ms against 229 ms before,
``single_step`` with the same 4 registers 75 ms: 0.34 of its throughput
against 0.32 (one run, interleaved, CPU time; the machine loaded by a
training sweep, which slows every figure here by up to half against the
ones above), and an inference step of the layer 9 % more (0.93 against
0.87 ms CPU: the fast weights joined to their biases and split again each
call); the inner gradient 0.30 ms
analytic against 0.76 ms autograd (CPU time). ``ltbench train`` at tiny from
the single-step base (2,400 steps, context 64) took 10.6 CPU minutes (17.8
on the clock, beside the sweep and another training); its held-out chunk
error (0.11 of the mean action's) and probe (0.925) stayed where they were.
Peak training memory with segments of 64 rose from 80 to 105 MiB (every
pass keeps its 2N rows). What bounds it: of the scan's
56 ms a layer and step (forward 25, backward 31), 15 are the fixed cost of
its ops (the same scan on rows of one channel), the rest their work on rows
of 16 channels (in the forward a quarter of it GELU's erf and exp over 18 x
64 values a row and pass); 0.6 of ``single_step``'s throughput needs the
pass fused into one kernel, not fewer PyTorch ops.
On a toy recall task (a sign shown at t = 0 only, to be reproduced at
every step of 8), two blocks at d 32 reached 100 % at t = 7 after 300
steps with either fast model; the memoryless model, 48 %.
"""

from __future__ import annotations

import itertools
import math
import statistics
import time
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.autograd.function import once_differentiable

from ltbench.core.errors import ConfigError
from ltbench.learning.model import ROPE_THETA, ModelConfig, rope

FAST_MODELS = ("mlp", "linear")
TOKEN_SETS = ("state", "state+action", "all")
BASE_LR = 0.1
INNER_LN_EPS = 1e-6
CHECKPOINT_GROUP = 64
INIT_STD = 0.02
MLP_EXPANSION = 4
PREFIX = "ttt"

FastWeights = tuple[Tensor, ...]
"""``(W1, b1)`` or ``(W1, b1, W2, b2)``, batch first: W (B, nh, d_in, d_out), b (B, nh, d_out)."""
STATE_NAMES = ("w1", "b1", "w2", "b2")


# ------------------------------------------------------------- fast model
def gelu(z: Tensor) -> Tensor:
    """Exact GELU, ``z * Phi(z)`` (``F.gelu(z, approximate="none")``)."""
    return F.gelu(z)


def _layers(w: FastWeights) -> list[tuple[Tensor, Tensor]]:
    assert len(w) in (2, 4), len(w)
    return [(w[i], w[i + 1]) for i in range(0, len(w), 2)]


def _inner(w: FastWeights, x: Tensor) -> tuple[Tensor, list[Tensor], list[Tensor]]:
    """``g_W(x)`` for x (B, nh, N, hd), with the layer inputs and the
    pre-activations the backward pass needs."""
    inputs: list[Tensor] = [x]
    pre: list[Tensor] = []
    layers = _layers(w)
    h = x
    for i, (weight, bias) in enumerate(layers):
        z = h @ weight + bias[..., None, :]  # (B, nh, N, d_out)
        if i == len(layers) - 1:
            return z, inputs, pre
        pre.append(z)
        h = gelu(z)
        inputs.append(h)
    raise AssertionError("unreachable")


def _normalise(z: Tensor, eps: float) -> tuple[Tensor, Tensor]:
    mu = z.mean(-1, keepdim=True)
    std = torch.sqrt(z.var(-1, keepdim=True, unbiased=False) + eps)
    return (z - mu) / std, std


def fast_forward(w: FastWeights, x: Tensor, ln_w: Tensor, ln_b: Tensor,
                 eps: float = INNER_LN_EPS) -> Tensor:
    """``f_W(x) = x + LN(g_W(x))``; x (B, nh, N, hd), ln_w and ln_b (nh, hd)."""
    z, _, _ = _inner(w, x)
    xhat, _ = _normalise(z, eps)
    return x + xhat * ln_w[:, None] + ln_b[:, None]


def inner_loss(w: FastWeights, k: Tensor, v: Tensor, coef: Tensor, ln_w: Tensor, ln_b: Tensor,
               eps: float = INNER_LN_EPS) -> Tensor:
    """``sum_{b,h,n} coef ||f_W(k) - v||^2``, the inner objective (autograd's oracle).

    k, v (B, nh, N, hd); coef (B, nh, N). Summing over batch rows and heads
    keeps them independent: each row's gradient is its own.
    """
    err = fast_forward(w, k, ln_w, ln_b, eps) - v
    return (coef[..., None] * err * err).sum()


def inner_grad(w: FastWeights, k: Tensor, v: Tensor, coef: Tensor, ln_w: Tensor, ln_b: Tensor,
               eps: float = INNER_LN_EPS) -> FastWeights:
    """The analytic gradient of :func:`inner_loss` w.r.t. ``w``, in torch ops.

    ``G_P = 2 coef (P - V)``; through the inner LayerNorm
    ``G_Z = (G_x - mean(G_x) - xhat * mean(G_x * xhat)) / std`` with
    ``G_x = G_P * ln_w``; then per layer, last first, ``dW = A^T G_Z``,
    ``db = sum_n G_Z`` and ``G_Z <- (G_Z W^T) * GELU'(Z_prev)``.

    The formulas of the scan's inner step (:func:`_scan_forward`, on rows
    ``B * nh``); not differentiable by autograd (the scan writes out its own
    backward).
    """
    b, nh, n, hd = k.shape
    rows = b * nh
    lw, lb = _rows(ln_w, b), _rows(ln_b, b)
    kr, vr = k.reshape(rows, n, hd), v.reshape(rows, n, hd)
    layers = [(w[i].reshape(rows, *w[i].shape[2:]), w[i + 1].reshape(rows, 1, -1))
              for i in range(0, len(w), 2)]
    inputs, dphi = [kr], []
    for weight, bias in layers[:-1]:  # the hidden layer (mlp): GELU and GELU'
        z1 = torch.baddbmm(bias, kr, weight)
        cdf = torch.erf(z1 * _INV_SQRT2).mul_(0.5).add_(0.5)
        inputs.append(z1 * cdf)
        dphi.append(torch.addcmul(cdf, z1, z1.square().mul_(-0.5).exp_(), value=_INV_SQRT_2PI))
    z2 = torch.baddbmm(layers[-1][1], inputs[-1], layers[-1][0])
    x, mu, rs = torch.native_layer_norm(z2, [hd], None, None, eps)
    g = _ln_backward((kr - vr + lb + x * lw) * (2.0 * coef.reshape(rows, n, 1) * lw), z2, mu, rs)
    grads = [torch.bmm(inputs[-1].mT, g), g.sum(1)]
    if dphi:
        g1 = torch.bmm(g, layers[1][0].mT).mul_(dphi[0])
        grads[:0] = [torch.bmm(kr.mT, g1), g1.sum(1)]
    return tuple(z.reshape(f.shape) for z, f in zip(grads, w, strict=True))


# ------------------------------------------------------------- the scan
# The scan works on rows r = b * nh + h (one head of one batch row): each
# layer of the fast model as one matrix with its bias as the last row,
# ``[W; b]`` (R, d_in + 1, d_out), and its inputs with a ones column last,
# so a layer is one ``bmm`` over all rows and heads and its inner step
# another. Its backward is written out (:func:`_scan_backward`; the tests
# hold it to gradcheck and to autograd through the reference form): at 9
# tokens of 16 channels a row the tensors are tiny and much of the cost is
# the number of ops, so each pass is one fixed list of them on all its 2N
# rows (a timestep's queries, then the next one's keys, zeros where a pass
# has none), and everything off the recursion is done for all passes at
# once, before the loop or after it.
_INV_SQRT2 = 1.0 / math.sqrt(2.0)
_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _rows(p: Tensor, b: int) -> Tensor:
    """A per-head slow tensor (nh, ...) as rows (B * nh, ...); a vector per
    head becomes (R, 1, d)."""
    out = p.unsqueeze(0).expand(b, *p.shape)
    return out.reshape(b * p.shape[0], *((1,) if p.dim() == 2 else ()), *p.shape[1:])


def _unrows(g: Tensor, b: int, shape: torch.Size) -> Tensor:
    """The gradient of :func:`_rows`: summed over the batch."""
    return g.reshape(b, *shape).sum(0)


def augment(w: Sequence[Tensor]) -> tuple[Tensor, ...]:
    """Fast weights ``(W1, b1[, W2, b2])`` (..., d_in, d_out) and (..., d_out)
    as the scan's ``([W1; b1][, [W2; b2]])`` (..., d_in + 1, d_out)."""
    return tuple(torch.cat([w[i], w[i + 1].unsqueeze(-2)], -2) for i in range(0, len(w), 2))


def unaugment(wa: Sequence[Tensor]) -> FastWeights:
    """The inverse of :func:`augment` (views)."""
    return tuple(z for a in wa for z in (a[..., :-1, :], a[..., -1, :]))


_CONSTANTS: dict[tuple[torch.dtype, torch.device], tuple[Tensor, ...]] = {}


def _constants(like: Tensor) -> tuple[Tensor, ...]:
    """``1 / sqrt(2)``, ``1 / 2``, ``-1 / 2`` and ``2`` as 0-d tensors of like's
    dtype and device (a Python number costs a conversion per op)."""
    key = (like.dtype, like.device)
    if key not in _CONSTANTS:
        with torch.inference_mode(False), torch.no_grad():
            _CONSTANTS[key] = tuple(torch.tensor(c, dtype=like.dtype, device=like.device)
                                    for c in (_INV_SQRT2, 0.5, -0.5, 2.0))
    return _CONSTANTS[key]


def _ln_backward(g: Tensor, z: Tensor, mu: Tensor, rs: Tensor) -> Tensor:
    """``rs (g - mean(g) - xhat mean(g xhat))``: the gradient through an
    affine-free LayerNorm of z (over the last axis), given its mean and rstd
    (contiguous: the aten op reads them as if they were)."""
    out: Tensor = torch.ops.aten.native_layer_norm_backward(
        g, z, [z.shape[-1]], mu, rs, None, None, [True, False, False])[0]
    return out


def _plan(g: int, resets: Sequence[bool]) -> list[tuple[int | None, int | None]]:
    """The passes through the fast model over G timesteps: ``(iq, ik)``, the
    apply of timestep iq (its queries) and the inner step of timestep ik (its
    keys). Timestep i's queries read the weights that timestep i + 1's keys
    update, so one pass does both, unless i + 1 resets them."""
    passes: list[tuple[int | None, int | None]] = []
    for i in range(g):
        if i == 0 or resets[i]:
            if i:
                passes.append((i - 1, None))
            passes.append((None, i))
        else:
            passes.append((i - 1, i))
    passes.append((g - 1, None))
    return passes


class _Tape:
    """One scan's passes (:func:`_plan`) and their inputs (:meth:`inputs`);
    with ``keep``, appended pass by pass, what the reverse reads: the
    weights read, the hidden layer's pre-activation ``z1``, output ``aa``
    (a ones column last), ``GELU'`` ``dphi`` and ``exp(-z1^2 / 2)`` ``e1``,
    the inner LayerNorm's input ``z2``, mean, rstd and output ``xh``, and
    the inner gradient's ``gz`` (at the LayerNorm's input), ``ga`` and
    ``gz1`` (the hidden layer's output and input; None on a pass without
    keys). Tensors of one pass each, not buffers over all of them: the
    allocator reuses small blocks, and a buffer of megabytes returned at
    each step faults its pages in again at the next."""

    def __init__(self, q: Tensor, k: Tensor, v: Tensor, coef: Tensor, lw: Tensor, lb: Tensor,
                 mlp: bool, resets: Sequence[bool], keep: bool) -> None:
        g, rows, n, hd = q.shape
        self.plan = _plan(g, resets)
        self.qp = [p for p, (iq, _) in enumerate(self.plan) if iq is not None]
        self.kp = [p for p, (_, ik) in enumerate(self.plan) if ik is not None]
        npass, m = len(self.plan), 2 * n
        self.n, self.mlp, self.keep = n, mlp, keep
        self.kvb = k - v + lb  # (G, R, N, hd)
        self.cl = 2.0 * coef * lw
        kvbcl, lwcl = self.kvb * self.cl, lw * self.cl
        self.ones = q.new_ones(rows, m, 1)
        if keep:  # every pass's 2N rows at once, zeros where it has none
            # the passes holding queries, keys: without resets 1 .. G and 0 .. G-1
            qs: slice | list[int] = slice(1, None) if npass == g + 1 else self.qp
            ks: slice | list[int] = slice(0, g) if npass == g + 1 else self.kp
            self.xa = q.new_zeros(npass, rows, m, hd + 1)
            self.xa[..., hd] = 1.0
            self.xa[qs, :, :n, :hd] = q
            self.xa[ks, :, n:, :hd] = k
            self.kvbcl, self.lwcl = (q.new_zeros(npass, rows, m, hd) for _ in range(2))
            self.kvbcl[ks, :, n:] = kvbcl
            self.lwcl[ks, :, n:] = lwcl
            # each pass's slices once (an index is an op; a list lookup is not)
            self.xa_p, self.kvbcl_p, self.lwcl_p = (z.unbind(0) for z in (
                self.xa, self.kvbcl, self.lwcl))
        else:  # each pass's own rows when it comes
            self.q, self.k, self.kvbcl_k, self.lwcl_k = (z.unbind(0) for z in (q, k, kvbcl,
                                                                                lwcl))
            self.none = q.new_zeros(rows, n, hd)
        self.w2: list[Tensor] = []  # W2, its bias row left out, and its transpose
        self.w2t: list[Tensor] = []
        self.w: list[list[Tensor]] = []
        self.z1: list[Tensor] = []
        self.aa: list[Tensor] = []
        self.dphi: list[Tensor] = []
        self.e1: list[Tensor] = []
        self.z2: list[Tensor] = []
        self.xh: list[Tensor] = []
        self.mu: list[Tensor] = []
        self.rs: list[Tensor] = []
        self.gz: list[Tensor | None] = []
        self.ga: list[Tensor | None] = []
        self.gz1: list[Tensor | None] = []

    def inputs(self, p: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """Pass p's rows, queries then keys, a ones column last (R, M, hd + 1);
        the key rows' ``(k - v + ln_b) cl`` and ``ln_w cl`` (R, M, hd, zero on
        the query rows); and a ones column (R, M, 1). With ``keep`` all 2N
        rows (the reverse reads whole passes), else only those the pass has
        (inference steps one timestep: two passes of N)."""
        if self.keep:
            return self.xa_p[p], self.kvbcl_p[p], self.lwcl_p[p], self.ones
        iq, ik = self.plan[p]
        ones = self.ones[:, :self.n]
        if ik is None:
            assert iq is not None
            return torch.cat([self.q[iq], ones], -1), self.none, self.none, ones
        if iq is None:
            return torch.cat([self.k[ik], ones], -1), self.kvbcl_k[ik], self.lwcl_k[ik], ones
        return (torch.cat([torch.cat([self.q[iq], self.k[ik]], 1), self.ones], -1),
                torch.cat([self.none, self.kvbcl_k[ik]], 1),
                torch.cat([self.none, self.lwcl_k[ik]], 1), self.ones)


def _scan_forward(q: Tensor, k: Tensor, v: Tensor, coef: Tensor, lw: Tensor, lb: Tensor,
                  fast: Sequence[Tensor], w0: Sequence[Tensor], starts: Tensor,
                  resets: list[bool], eps: float, keep: bool,
                  ) -> tuple[Tensor, tuple[Tensor, ...], _Tape]:
    """The layer's scan over G timesteps on rows: per timestep, the inner
    update then the apply, in the passes of :func:`_plan`.

    q, k, v (G, R, N, hd); coef (G, R, N, 1); lw, lb (R, 1, hd); fast and
    w0 rows, as :func:`augment` gives them; starts (G, R, 1, 1) bool,
    ``resets[i] = starts[i].any()``. Returns o (G, R, N, hd), the fast
    weights after G and the tape (``keep``: every pass's, for the reverse).
    """
    n, hd = q.shape[2], q.shape[3]
    mlp = len(fast) == 2
    tape = _Tape(q, k, v, coef, lw, lb, mlp, resets, keep)
    inv_sqrt2, half, neg_half, _ = _constants(q)
    hidden = fast[0].shape[-1]
    w = list(fast)
    xq: list[Tensor] = []  # the queries' rows of the outputs
    for p, (iq, ik) in enumerate(tape.plan):
        if ik is not None and resets[ik]:
            w = [torch.where(starts[ik], a, c) for a, c in zip(w0, w, strict=True)]
        xa, kvbcl, lwcl, ones = tape.inputs(p)
        if mlp:
            z1 = torch.bmm(xa, w[0])
            cdf = torch.erf(z1 * inv_sqrt2).mul_(half).add_(half)
            aa = torch.cat([z1 * cdf, ones], -1)
            e1 = torch.mul(z1, z1).mul_(neg_half).exp_()
            dphi = torch.addcmul(cdf, z1, e1, value=_INV_SQRT_2PI)
            z2 = torch.bmm(aa, w[1])
            w2 = w[1][:, :hidden]
            w2t = w2.mT
            if keep:
                tape.w2.append(w2)
                tape.w2t.append(w2t)
        else:
            z2 = torch.bmm(xa, w[0])
        x, mu, rs = torch.native_layer_norm(z2, [hd], None, None, eps)
        if iq is not None:
            xq.append(x[:, :n])
        if keep:
            tape.xh.append(x)
            tape.w.append(w)
            tape.z2.append(z2)
            tape.mu.append(mu)
            tape.rs.append(rs)
            if mlp:
                tape.z1.append(z1)
                tape.aa.append(aa)
                tape.dphi.append(dphi)
                tape.e1.append(e1)
        gz = ga = gz1 = None
        if ik is not None:  # the inner step, W <- W - grad
            gz = _ln_backward(torch.addcmul(kvbcl, x, lwcl), z2, mu, rs)
            if mlp:
                ga = torch.bmm(gz, w2t)
                gz1 = ga * dphi
                w = [torch.baddbmm(w[0], xa.mT, gz1, alpha=-1),
                     torch.baddbmm(w[1], aa.mT, gz, alpha=-1)]
            else:
                w = [torch.baddbmm(w[0], xa.mT, gz, alpha=-1)]
        if keep:
            tape.gz.append(gz)
            tape.ga.append(ga)
            tape.gz1.append(gz1)
    o = torch.addcmul(q + lb, torch.stack(xq), lw)
    # the last pass read the weights after G (its keys none): a copy, as ctx keeps the tape
    return o, tuple(z.clone() if keep else z for z in w), tape


class _Prep:
    """What the reverse reads for every pass, made at once before its loop:
    the stacked ``xh``, ``gz`` (zero on a pass without keys) and rstd, the
    inner LayerNorm's reverse terms ``-m2r``, ``-nrgx``, ``-rxd`` and
    ``-ln_w cl``, ``[xh, gz]`` per token row (for ``t1, t2``), and the
    output's gradient times ``ln_w`` on the query rows (P, R, 2N, ...)."""

    def __init__(self, tape: _Tape, lw: Tensor, d_out: Tensor) -> None:
        n, rows, hd = tape.n, d_out.shape[1], d_out.shape[3]
        self.xh = torch.stack(tape.xh)
        self.zero = self.xh.new_zeros(rows, 2 * n, hd)
        self.gz = torch.stack([self.zero if z is None else z for z in tape.gz])
        self.rs = torch.stack(tape.rs)
        gx = torch.addcmul(tape.kvbcl, self.xh, tape.lwcl)  # zero on the query rows
        rs_n = self.rs * (1.0 / hd)
        self.nm2r = (gx * self.xh).mean(-1, keepdim=True).mul_(self.rs)
        self.nnrgx, self.nrxd = gx * rs_n, self.xh * rs_n
        nlwcl = tape.lwcl.neg()
        xg = torch.stack([self.xh, self.gz], -1).view(len(tape.plan), -1, hd, 2)
        dolw = torch.zeros_like(self.xh)
        dolw[tape.qp, :, :n] = d_out * lw
        # per pass (an index is an op; a list lookup is not)
        self.rs_p, self.nm2r_p, self.nnrgx_p, self.nrxd_p, self.nlwcl_p, self.xg_p, \
            self.dolw_p = (z.unbind(0) for z in (self.rs, self.nm2r, self.nnrgx, self.nrxd,
                                                  nlwcl, xg, dolw))
        self.two = _constants(self.xh)[3]
        if tape.mlp:  # -dGa, a zero column last
            self.qa = d_out.new_zeros(rows, 2 * n, tape.z1[0].shape[-1] + 1)
            self.qa_f = self.qa[..., :-1]


def _reverse_pass(tape: _Tape, prep: _Prep, p: int, u: list[Tensor], ut: list[Tensor],
                  ) -> tuple[Tensor, Tensor]:
    """Reverse pass p: ``u``, the gradient of its output weights, becomes
    that of the weights it read (in place; ``ut`` its weights' transposes,
    bias rows left out); returns the gradient of its rows ``dx`` (R, 2N,
    hd) and ``-dGx``."""
    hd, mlp = prep.xh.shape[-1], tape.mlp
    xa, w, z2, mu, rs, gz = (tape.xa_p[p], tape.w[p], tape.z2[p], tape.mu[p], prep.rs_p[p],
                             tape.gz[p])
    inner, ngx, t1, t2, p1 = prep.dolw_p[p], prep.zero, None, None, None
    if gz is not None:  # the inner step's reverse, up to the LayerNorm's input
        nz = torch.bmm(xa, u[0])
        if mlp:
            p1 = nz  # -dGz1
            qa = torch.mul(p1, tape.dphi[p], out=prep.qa_f)
            nz = torch.bmm(tape.aa[p], u[1]).baddbmm_(qa, tape.w2[p])
        t1, t2 = torch.bmm(nz.view(-1, 1, hd), prep.xg_p[p]).view(*nz.shape[:2], 2).split(1, -1)
        ngx = _ln_backward(nz, z2, mu, rs)
        inner = torch.addcmul(inner, ngx, prep.nlwcl_p[p]).addcmul_(nz, prep.nm2r_p[p]) \
            .addcmul_(prep.nnrgx_p[p], t1)
    zb = _ln_backward(inner, z2, mu, rs)
    if t2 is not None:
        zb.addcmul_(prep.nrxd_p[p], t2)
    y = zb
    if mlp:  # back through the hidden layer
        y = torch.bmm(zb, tape.w2t[p])
        if gz is not None:
            y.baddbmm_(gz, ut[1], alpha=-1)
        y.mul_(tape.dphi[p])
        ga = tape.ga[p]
        if ga is not None and p1 is not None:  # dGz1 Ga GELU''(Z1), GELU'' = phi (2 - z^2)
            z1 = tape.z1[p]
            y.addcmul_(p1, torch.addcmul(prep.two, z1, z1, value=-1).mul_(tape.e1[p]).mul_(ga),
                       value=-_INV_SQRT_2PI)
    dx = torch.bmm(y, w[0][:, :hd].mT)  # (R, 2N, hd)
    if gz is not None:
        g_in = tape.gz1[p] if mlp else gz
        assert g_in is not None
        dx.baddbmm_(g_in, ut[0], alpha=-1)
    u[0].baddbmm_(xa.mT, y)
    if mlp:
        u[1].baddbmm_(tape.aa[p].mT, zb)
        if gz is not None:
            u[1].baddbmm_(prep.qa.mT, gz, alpha=-1)
    return dx, ngx


def _scan_backward(tape: _Tape, lw: Tensor, coef: Tensor, starts: Tensor, resets: list[bool],
                   d_out: Tensor, d_fast: Sequence[Tensor]) -> tuple[Any, ...]:
    """The reverse of :func:`_scan_forward` (keep), pass by pass, last first
    (:func:`_reverse_pass`), from ``U = dL/dW'`` (the gradient of a pass's
    updated weights): the gradients of q, k, v, coef (G, R, ...), ln_w and
    ln_b (R, 1, hd), the incoming fast weights and W0 (rows, augmented).

    A pass is reversed at once: its queries' rows (the apply) and its keys'
    rows (the inner step) share each product with W. Signs: ``nz = -dGz``
    and ``qa = -dGa``, so that each product is one ``baddbmm``; the inner
    LayerNorm's reverse ``dZ2 = LNb(dx + m2r dGz + nrgx t1 + cl ln_w LNb(dGz))
    + rxd t2``, ``t1 = x . dGz``, ``t2 = gz . dGz`` (each token's row), from
    its gradient ``Gz = LNb(gx)``. What is only hd wide and off the
    recursion is done for every pass at once, before the loop (:class:`_Prep`)
    or after it.
    """
    n = tape.n
    prep = _Prep(tape, lw, d_out)
    dx, ngx = [prep.zero] * len(tape.plan), [prep.zero] * len(tape.plan)
    u = [d.clone() for d in d_fast]  # dL/d(the pass's output weights), updated in place
    d_w0 = [torch.zeros_like(d) for d in d_fast]

    def transposes(u: list[Tensor]) -> list[Tensor]:  # views: they follow u's updates
        return [d[:, :-1].mT for d in u]

    ut = transposes(u)
    for p in range(len(tape.plan) - 1, -1, -1):
        dx[p], ngx[p] = _reverse_pass(tape, prep, p, u, ut)
        ik = tape.plan[p][1]
        if ik is not None and resets[ik]:  # the weights this pass read were reset to W0
            reset = starts[ik]
            d_w0 = [acc + torch.where(reset, d, 0.0) for acc, d in zip(d_w0, u, strict=True)]
            u = [torch.where(reset, 0.0, d) for d in u]
            ut = transposes(u)
    # the hd-wide rest for every timestep at once: gx = (k - v + ln_b + x ln_w) cl
    n_gx = torch.stack([ngx[p][:, n:] for p in tape.kp]).neg_()  # dGx (G, R, N, hd)
    x_k, x_q = prep.xh[tape.kp, :, n:], prep.xh[tape.qp, :, :n]
    e = torch.addcmul(tape.kvb, x_k, lw)
    n_e, n_gx_e = n_gx * tape.cl, n_gx * e
    d_lb = d_out.sum((0, 2)) + n_e.sum((0, 2))
    d_lw = ((d_out * x_q).sum((0, 2)) + (n_e * x_k).sum((0, 2))
            + (n_gx_e * coef).sum((0, 2)).mul_(2.0))
    d_coef = (n_gx_e * lw).sum(-1, keepdim=True).mul_(2.0)
    d_q = torch.stack([dx[p][:, :n] for p in tape.qp]).add_(d_out)
    d_k = torch.stack([dx[p][:, n:] for p in tape.kp]).add_(n_e)
    return d_q, d_k, n_e.neg(), d_coef, d_lw[:, None], d_lb[:, None], u, d_w0


class _Scan(torch.autograd.Function):
    """:func:`_scan_forward`, differentiable, with its backward written out
    (:func:`_scan_backward`).

    Inputs ``(meta, q, k, v, coef, ln_w, ln_b, *fast, *w0)`` with ln_w,
    ln_b and w0 per head, fast and w0 as :func:`augment` gives them;
    ``meta = (starts, resets, eps, recompute)``. Returns ``(o, *fast)``.
    With ``recompute`` the forward keeps only its inputs and the backward
    runs it again (the checkpointed groups of long contexts); else it keeps
    every pass's tape.
    """

    @staticmethod
    def forward(ctx: Any, meta: tuple[Tensor, list[bool], float, bool], q: Tensor, k: Tensor,
                v: Tensor, coef: Tensor, ln_w: Tensor, ln_b: Tensor, *tensors: Tensor,
                ) -> tuple[Tensor, ...]:
        starts, resets, eps, recompute = meta
        nf = len(tensors) // 2
        b = q.shape[1] // ln_w.shape[0]
        lw, lb = _rows(ln_w, b), _rows(ln_b, b)
        w0 = tuple(_rows(p, b) for p in tensors[nf:])
        o, fast, tape = _scan_forward(q, k, v, coef, lw, lb, tensors[:nf], w0, starts, resets,
                                      eps, keep=not recompute)
        ctx.meta, ctx.b = meta, b
        ctx.shapes = [p.shape for p in (ln_w, *tensors[nf:])]
        if recompute:
            ctx.save_for_backward(q, k, v, coef, ln_w, ln_b, *tensors)
        else:
            ctx.tape, ctx.lw, ctx.coef = tape, lw, coef
        return (o, *fast)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, d_out: Tensor, *d_fast: Tensor) -> tuple[Tensor | None, ...]:
        starts, resets, eps, recompute = ctx.meta
        b = ctx.b
        if recompute:
            q, k, v, coef, ln_w, ln_b, *tensors = ctx.saved_tensors
            nf = len(tensors) // 2
            lw, lb = _rows(ln_w, b), _rows(ln_b, b)
            w0 = tuple(_rows(p, b) for p in tensors[nf:])
            tape = _scan_forward(q, k, v, coef, lw, lb, tensors[:nf], w0, starts, resets, eps,
                                 keep=True)[2]
        else:
            tape, lw, coef = ctx.tape, ctx.lw, ctx.coef
        d_q, d_k, d_v, d_coef, d_lw, d_lb, d_fast_in, d_w0 = _scan_backward(
            tape, lw, coef, starts, resets, d_out, d_fast)
        shape, *w0_shapes = ctx.shapes
        return (None, d_q, d_k, d_v, d_coef, _unrows(d_lw, b, shape), _unrows(d_lb, b, shape),
                *d_fast_in, *(_unrows(g, b, s) for g, s in zip(d_w0, w0_shapes, strict=True)))


# --------------------------------------------------------------------- RoPE
def positions(pos0: Tensor, episode_start: Tensor) -> Tensor:
    """The timestep index of each (b, t) since its episode's start, (B, T).

    ``pos0`` (B,) is the index the first timestep takes unless it starts an
    episode; ``episode_start[b, t]`` restarts the count at 0.
    """
    t = episode_start.shape[1]
    steps = torch.arange(t, device=episode_start.device).expand_as(episode_start)
    last = torch.cummax(torch.where(episode_start, steps, torch.full_like(steps, -1)), 1).values
    return torch.where(last >= 0, steps - last, pos0[:, None] + steps)


# -------------------------------------------------------------------- layer
class TTTLayer(nn.Module):
    """TTT across timesteps over ``n_tokens`` DiT tokens per timestep, of
    which those in ``token_index`` take part (see the module docstring)."""

    token_index: Tensor

    def __init__(self, d_model: int, n_heads: int, n_tokens: int, token_index: Sequence[int],
                 fast_model: str = "mlp", base_lr: float = BASE_LR,
                 rope_theta: float = ROPE_THETA, checkpoint_group: int = CHECKPOINT_GROUP,
                 ) -> None:
        super().__init__()
        if fast_model not in FAST_MODELS:
            raise ConfigError(f"fast_model must be one of {FAST_MODELS}, got {fast_model!r}")
        if d_model % n_heads or (d_model // n_heads) % 2:
            raise ConfigError(
                f"Got {d_model} for `d_model` and {n_heads} for `n_heads`; need an even "
                "head width d_model / n_heads (RoPE rotates pairs of channels)"
            )
        index = sorted(set(int(i) for i in token_index))
        if not index or index[0] < 0 or index[-1] >= n_tokens:
            raise ConfigError(f"token_index {list(token_index)} must be a non-empty subset of "
                              f"range({n_tokens})")
        if checkpoint_group < 0:
            raise ConfigError(f"checkpoint_group must be >= 0, got {checkpoint_group}")
        self.d_model, self.n_heads, self.n_tokens = d_model, n_heads, n_tokens
        self.head_dim = hd = d_model // n_heads
        self.fast_model, self.base_lr, self.rope_theta = fast_model, base_lr, rope_theta
        self.checkpoint_group = checkpoint_group
        self.register_buffer("token_index", torch.tensor(index, dtype=torch.long),
                             persistent=False)
        self.norm = nn.LayerNorm(d_model)
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.lr_proj = nn.Linear(d_model, n_heads)
        nn.init.normal_(self.lr_proj.weight, std=INIT_STD)
        nn.init.zeros_(self.lr_proj.bias)
        widths = [hd, MLP_EXPANSION * hd, hd] if fast_model == "mlp" else [hd, hd]
        w0: list[nn.Parameter] = []
        for d_in, d_out in itertools.pairwise(widths):
            w0.append(nn.Parameter(torch.randn(n_heads, d_in, d_out) * INIT_STD))
            w0.append(nn.Parameter(torch.zeros(n_heads, d_out)))
        self.w0 = nn.ParameterList(w0)
        """The learned initial fast weights ``W1, b1[, W2, b2]`` (nh, ...)."""
        self.ttt_norm_weight = nn.Parameter(torch.ones(n_heads, hd))
        self.ttt_norm_bias = nn.Parameter(torch.zeros(n_heads, hd))
        self.post_norm = nn.LayerNorm(d_model)
        self.o_proj = nn.Linear(d_model, d_model, bias=False)

    @property
    def state_names(self) -> tuple[str, ...]:
        return STATE_NAMES[: len(self.w0)]

    def initial_state(self, batch: int, device: torch.device | str | None = None,
                      start_step: Tensor | None = None) -> dict[str, Tensor]:
        """``W0`` per batch row (an expanded view: differentiable w.r.t. ``W0``)
        and position 0, or each row's ``start_step`` (a sequence cut from the
        middle of an episode counts its RoPE index from its true step)."""
        dev = self.w0[0].device if device is None else torch.device(device)
        state = {name: p.to(dev).expand(batch, *p.shape)
                 for name, p in zip(self.state_names, self.w0, strict=True)}
        state["pos"] = (torch.zeros(batch, dtype=torch.long, device=dev) if start_step is None
                        else start_step.to(device=dev, dtype=torch.long).expand(batch).clone())
        return state

    def forward(self, x: Tensor, state: dict[str, Tensor], episode_start: Tensor,
                ) -> tuple[Tensor, dict[str, Tensor]]:
        """x (B, T, L, D), episode_start (B, T) -> out (B, T, L, D), state after T."""
        b, t, n_tok, d = x.shape
        if n_tok != self.n_tokens or d != self.d_model:
            raise ValueError(f"TTTLayer built for (L, D) = ({self.n_tokens}, {self.d_model}), "
                             f"got {(n_tok, d)}")
        nh, hd = self.n_heads, self.head_dim
        n = self.token_index.numel()
        rows = b * nh
        xs = self.norm(x if n == n_tok else x.index_select(2, self.token_index))  # (B, T, N, D)
        pos = positions(state["pos"], episode_start)  # (B, T)
        # the q, k, v and learning-rate projections as one product
        qk, v, lr = F.linear(xs, torch.cat([self.q_proj.weight, self.k_proj.weight,
                                            self.v_proj.weight, self.lr_proj.weight])
                             ).split([2 * d, d, nh], -1)
        qk = rope(qk.reshape(b, t, n, 2 * nh, hd), pos, self.rope_theta, torch.float64)
        v = v.reshape(b, t, n, nh, hd)
        eta = self.base_lr * torch.sigmoid(lr + self.lr_proj.bias)  # (B, T, N, nh)
        coef = (eta / (n * hd)).permute(1, 0, 3, 2).reshape(t, rows, n, 1)

        def to_rows(y: Tensor) -> Tensor:  # (B, T, N, nh, hd) -> (T, B * nh, N, hd)
            return y.permute(1, 0, 3, 2, 4).reshape(t, rows, n, hd)

        q, k, v = to_rows(qk[..., :nh, :]), to_rows(qk[..., nh:, :]), to_rows(v)
        fast = augment([state[name].reshape(rows, *state[name].shape[2:])
                        for name in self.state_names])  # [W; b] (R, d_in + 1, d_out)
        starts = episode_start.t()[:, :, None].expand(t, b, nh).reshape(t, rows, 1, 1)
        resets = episode_start.any(0).tolist()
        slow = (self.ttt_norm_weight, self.ttt_norm_bias)
        w0 = augment(list(self.w0))
        grad = torch.is_grad_enabled()
        group = self.checkpoint_group or t
        recompute = grad and 0 < self.checkpoint_group < t
        outs = []
        for g0 in range(0, t, group):
            sl = slice(g0, g0 + group)
            args = (q[sl], k[sl], v[sl], coef[sl])
            if grad:
                meta = (starts[sl], resets[sl], INNER_LN_EPS, recompute)
                res = _Scan.apply(meta, *args, *slow, *fast, *w0)
                outs.append(res[0])
                fast = tuple(res[1:])
            else:
                lw, lb = (_rows(p, b) for p in slow)
                o_g, fast, _ = _scan_forward(*args, lw, lb, fast, tuple(_rows(p, b) for p in w0),
                                             starts[sl], resets[sl], INNER_LN_EPS, keep=False)
                outs.append(o_g)
        o = torch.cat(outs).view(t, b, nh, n, hd).permute(1, 0, 3, 2, 4).reshape(b, t, n, d)
        o = self.o_proj(self.post_norm(o))
        if n != n_tok:
            o = x.new_zeros(b, t, n_tok, d).index_copy(2, self.token_index, o)
        new_state = {name: f.reshape(state[name].shape)
                     for name, f in zip(self.state_names, unaugment(fast), strict=True)}
        new_state["pos"] = pos[:, -1] + 1
        return o, new_state


# ---------------------------------------------------------- configuration
def temporal_name(fast_model: str = "mlp", tokens: str = "all") -> str:
    """The ``ModelConfig.temporal`` string of a TTT layer: ``"ttt-mlp-all"`` etc."""
    if fast_model not in FAST_MODELS:
        raise ConfigError(f"fast_model must be one of {FAST_MODELS}, got {fast_model!r}")
    if tokens not in TOKEN_SETS:
        raise ConfigError(f"tokens must be one of {TOKEN_SETS}, got {tokens!r}")
    return f"{PREFIX}-{fast_model}-{tokens}"


def parse_temporal(name: str) -> tuple[str, str]:
    """``"ttt-<fast_model>-<tokens>"`` -> (fast_model, tokens)."""
    prefix, _, rest = name.partition("-")
    fast_model, _, tokens = rest.partition("-")
    if prefix != PREFIX:
        raise ConfigError(f"ModelConfig.temporal {name!r} is not a TTT layer; expected "
                          f"'{PREFIX}-<fast_model>-<tokens>', e.g. {temporal_name()!r}")
    temporal_name(fast_model, tokens)  # validates both
    return fast_model, tokens


def token_indices(tokens: str, registers: int, chunk: int) -> list[int]:
    """Which of a timestep's ``registers + 1 + chunk`` DiT tokens
    (registers, proprio, actions) a token set takes."""
    proprio = registers
    if tokens == "state":
        return [proprio]
    if tokens == "state+action":
        return list(range(proprio, proprio + 1 + chunk))
    if tokens == "all":
        return list(range(registers + 1 + chunk))
    raise ConfigError(f"tokens must be one of {TOKEN_SETS}, got {tokens!r}")


def ttt_factory(cfg: ModelConfig) -> TTTLayer:
    """The ``temporal_factory`` of RoboTTT: one layer, as ``cfg.temporal`` names it."""
    fast_model, tokens = parse_temporal(cfg.temporal)
    return TTTLayer(cfg.d_model, cfg.n_heads, cfg.tokens_per_timestep,
                    token_indices(tokens, cfg.registers, cfg.chunk), fast_model=fast_model)


def state_numel(state: Any) -> int:
    """Total elements of a (nested) temporal state."""
    if isinstance(state, Tensor):
        return state.numel()
    if isinstance(state, dict):
        return sum(state_numel(v) for v in state.values())
    if isinstance(state, list | tuple):
        return sum(state_numel(v) for v in state)
    return 0


# -------------------------------------------------------------- measuring
def inner_update_speed(d_model: int = 64, n_heads: int = 4, tokens: int = 33, batch: int = 1,
                       fast_model: str = "mlp", repeats: int = 300, seed: int = 0,
                       ) -> dict[str, Any]:
    """One inner gradient, analytic (:func:`inner_grad`, under
    ``torch.inference_mode``) against autograd on :func:`inner_loss`: median
    ms of each, interleaved, and their ratio (autograd / analytic)."""
    g = torch.Generator().manual_seed(seed)
    hd = d_model // n_heads
    widths = [hd, MLP_EXPANSION * hd, hd] if fast_model == "mlp" else [hd, hd]
    w: list[Tensor] = []
    for d_in, d_out in itertools.pairwise(widths):
        w += [torch.randn(batch, n_heads, d_in, d_out, generator=g) * INIT_STD,
              torch.zeros(batch, n_heads, d_out)]
    k, v = (torch.randn(batch, n_heads, tokens, hd, generator=g) for _ in range(2))
    coef = torch.full((batch, n_heads, tokens), BASE_LR / (tokens * hd))
    ln_w, ln_b = torch.ones(n_heads, hd), torch.zeros(n_heads, hd)
    params = [p.clone().requires_grad_() for p in w]

    def analytic() -> None:
        with torch.inference_mode():
            inner_grad(tuple(w), k, v, coef, ln_w, ln_b)

    def autograd() -> None:
        torch.autograd.grad(inner_loss(tuple(params), k, v, coef, ln_w, ln_b), params)

    times: dict[str, list[float]] = {"analytic": [], "autograd": []}
    for r in range(repeats + 10):
        for name, fn in (("analytic", analytic), ("autograd", autograd)):
            t0 = time.perf_counter()
            fn()
            if r >= 10:
                times[name].append(time.perf_counter() - t0)
    ms = {name: 1e3 * statistics.median(ts) for name, ts in times.items()}
    return {**{f"{k}_ms": v for k, v in ms.items()}, "ratio": ms["autograd"] / ms["analytic"],
            "d_model": d_model, "n_heads": n_heads, "tokens": tokens, "batch": batch,
            "fast_model": fast_model, "threads": torch.get_num_threads()}

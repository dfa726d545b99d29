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
  written out too (:class:`_Reverse`), checked against autograd through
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
from typing import Any, NamedTuple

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

    The same code as the scan's inner step (:func:`_inner_step`, on rows
    ``B * nh``); not differentiable by autograd (the scan writes out its own
    backward, :class:`_Scan`).
    """
    b, nh = k.shape[:2]
    rows = b * nh

    def row(z: Tensor) -> Tensor:  # (B, nh, ...) -> (R, ...), a vector -> (R, 1, d)
        return z.reshape(rows, *z.shape[2:]) if z.dim() == 4 else z.reshape(rows, 1, -1)

    lw, lb = _rows(ln_w, b), _rows(ln_b, b)
    kr, wr = row(k), tuple(row(f) for f in w)
    grads, _ = _inner_step(wr, kr, _fast_pass(wr, kr, eps), kr - row(v) + lb,
                           2.0 * row(coef[..., None]) * lw, lw)
    return tuple(g.reshape(f.shape) for g, f in zip(grads, w, strict=True))


# ------------------------------------------------------------- the scan
# The scan works on rows r = b * nh + h (one head of one batch row): W1 (R,
# d_in, d_out), biases (R, 1, d_out), a timestep's tokens (R, N, hd), so each
# product is one ``bmm`` over all rows and heads. Its backward is written out
# (:class:`_Scan`; the tests hold it to gradcheck and to autograd through
# the reference form): at 9 tokens of 16 channels a row the tensors are tiny
# and the cost is the number of ops, about 3 times as many with autograd
# through the inner gradient (the module docstring's timings).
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


def _gelu_parts(z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """``GELU(z)``, ``GELU'(z)`` and ``sqrt(2 pi) phi(z) = exp(-z^2 / 2)``
    (GELU as ``F.gelu``: ``z Phi(z)``, ``Phi(z) = (1 + erf(z / sqrt 2)) / 2``)."""
    inv_sqrt2, half, neg_half, _ = _constants(z)
    cdf = torch.erf(z * inv_sqrt2).mul_(half).add_(half)
    e = torch.mul(z, z).mul_(neg_half).exp_()
    return z * cdf, torch.addcmul(cdf, z, e, value=_INV_SQRT_2PI), e


def _ln_backward(g: Tensor, z: Tensor, mu: Tensor, rs: Tensor) -> Tensor:
    """``rs (g - mean(g) - xhat mean(g xhat))``: the gradient through an
    affine-free LayerNorm of z (over the last axis), given its mean and rstd.
    (The aten op reads mean and rstd as if contiguous: a view of some rows
    must be copied.)"""
    out: Tensor = torch.ops.aten.native_layer_norm_backward(
        g, z, [z.shape[-1]], mu.contiguous(), rs.contiguous(), None, None,
        [True, False, False])[0]
    return out


class _Pass(NamedTuple):
    """``g_W`` and the inner LayerNorm on rows (R, M, hd): the first layer's
    pre-activation z1, its GELU a, ``GELU'(z1)`` dphi and ``exp(-z1^2 / 2)``
    e1 (None for the linear fast model), then the LayerNorm's input z2, mean
    mu, rstd rs and output x."""

    z1: Tensor | None
    a: Tensor | None
    dphi: Tensor | None
    e1: Tensor | None
    z2: Tensor
    mu: Tensor
    rs: Tensor
    x: Tensor

    def tail(self, n: int) -> _Pass:
        """The last n rows (views)."""
        def cut(z: Tensor | None) -> Tensor | None:
            return None if z is None else z[:, -n:]

        return _Pass(cut(self.z1), cut(self.a), cut(self.dphi), cut(self.e1), self.z2[:, -n:],
                     self.mu[:, -n:], self.rs[:, -n:], self.x[:, -n:])


class _Inner(NamedTuple):
    """The inner gradient's intermediates on a timestep's keys (R, N, .):
    ``e = P - V``, the gradients gx, gz at the inner LayerNorm's output and
    input, and ga, gz1 at the hidden layer's output and input (gz again for
    the linear fast model)."""

    e: Tensor
    gx: Tensor
    gz: Tensor
    ga: Tensor
    gz1: Tensor


def _fast_pass(w: FastWeights, rows: Tensor, eps: float) -> _Pass:
    """:class:`_Pass` of rows (R, M, hd) through w, as :data:`FastWeights`
    but (R, ...) with biases (R, 1, d_out)."""
    z1 = a = dphi = e1 = None
    if len(w) == 4:
        z1 = torch.baddbmm(w[1], rows, w[0])
        a, dphi, e1 = _gelu_parts(z1)
        z2 = torch.baddbmm(w[3], a, w[2])
    else:
        z2 = torch.baddbmm(w[1], rows, w[0])
    x, mu, rs = torch.native_layer_norm(z2, [rows.shape[-1]], None, None, eps)
    return _Pass(z1, a, dphi, e1, z2, mu, rs, x)


def _inner_step(w: FastWeights, k: Tensor, f: _Pass, kvb: Tensor, cl: Tensor, lw: Tensor,
                ones: Tensor | None = None) -> tuple[FastWeights, _Inner]:
    """The inner gradient on rows, given the keys' pass f (k (R, N, hd)
    through w); ``kvb = k - v + ln_b``, ``cl = 2 coef ln_w`` (R, N, hd), lw
    (R, 1, hd).

    Returns the gradient, or with ``ones`` (R, 1, N) the updated weights
    ``w - grad`` (fused), and the intermediates.
    """
    e = torch.addcmul(kvb, f.x, lw)  # P - V
    gx = e * cl
    gz = ga = gz1 = _ln_backward(gx, f.z2, f.mu, f.rs)
    pairs = [(k, gz)]
    if f.a is not None and f.dphi is not None:
        ga = torch.bmm(gz, w[2].mT)
        gz1 = ga * f.dphi
        pairs = [(k, gz1), (f.a, gz)]
    out: list[Tensor] = []
    for (inp, g), (weight, bias) in zip(pairs, _layers(w), strict=True):
        if ones is None:
            out += [torch.bmm(inp.mT, g), g.sum(1, keepdim=True)]
        else:
            out += [torch.baddbmm(weight, inp.mT, g, alpha=-1),
                    torch.baddbmm(bias, ones, g, alpha=-1)]
    return tuple(out), _Inner(e, gx, gz, ga, gz1)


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


class _Saved(NamedTuple):
    """What the reverse of a scan needs: per pass ``(iq, ik, W, rows, pass,
    inner)``, and the keys, ``2 coef ln_w`` and the resets (G, ...)."""

    passes: list[tuple[int | None, int | None, FastWeights, Tensor, _Pass, _Inner | None]]
    k: Tensor
    cl: Tensor
    starts: Tensor
    resets: list[bool]


def _scan_forward(q: Tensor, k: Tensor, v: Tensor, coef: Tensor, lw: Tensor, lb: Tensor,
                  fast: FastWeights, w0: FastWeights, starts: Tensor, resets: list[bool],
                  eps: float, keep: bool) -> tuple[Tensor, FastWeights, _Saved | None]:
    """The layer's scan over G timesteps on rows: per timestep, the inner
    update then the apply, in the passes of :func:`_plan`.

    q, k, v (G, R, N, hd); coef (G, R, N, 1); lw, lb (R, 1, hd); fast and
    w0 rows; starts (G, R, 1, 1) bool, ``resets[i] = starts[i].any()``.
    Returns o (G, R, N, hd), the fast weights after G and (``keep``) what the
    reverse needs.
    """
    g, rows, n, _ = q.shape
    kvb = k - v + lb
    cl = 2.0 * coef * lw
    qb = q + lb
    qk = torch.cat([q[:-1], k[1:]], 2) if g > 1 else q  # timestep i's queries, i + 1's keys
    ones = q.new_ones(rows, 1, n)
    outs: list[Tensor] = [q] * g
    passes: list[tuple[int | None, int | None, FastWeights, Tensor, _Pass, _Inner | None]] = []
    w = fast
    for iq, ik in _plan(g, resets):
        if ik is not None and resets[ik]:
            w = tuple(torch.where(starts[ik], w0_, f) for w0_, f in zip(w0, w, strict=True))
        inp = q[iq] if ik is None else k[ik] if iq is None else qk[iq]
        f = _fast_pass(w, inp, eps)
        if iq is not None:
            outs[iq] = torch.addcmul(qb[iq], f.x if ik is None else f.x[:, :n], lw)
        used, inner = w, None
        if ik is not None:
            w, inner = _inner_step(w, k[ik], f if iq is None else f.tail(n), kvb[ik], cl[ik], lw,
                                   ones)
        if keep:  # (the last pass reads the weights returned: ctx must not hold them)
            last = ik is None and iq == g - 1
            passes.append((iq, ik, tuple(z.detach() for z in used) if last else used, inp, f,
                           inner))
    saved = _Saved(passes, k, cl, starts, resets) if keep else None
    return torch.stack(outs), w, saved


class _Scan(torch.autograd.Function):
    """:func:`_scan_forward`, differentiable, with its backward written out.

    Inputs ``(meta, q, k, v, coef, ln_w, ln_b, *fast, *w0)`` with ln_w,
    ln_b and w0 per head; ``meta = (starts, resets, eps, recompute)``.
    Returns ``(o, *fast)``. With ``recompute`` the forward keeps only its
    inputs and the backward runs it again (the checkpointed groups of long
    contexts); else it keeps every pass's intermediates.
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
        o, fast, saved = _scan_forward(q, k, v, coef, lw, lb, tensors[:nf], w0, starts, resets,
                                       eps, keep=not recompute)
        ctx.meta, ctx.b = meta, b
        ctx.shapes = [p.shape for p in (ln_w, *tensors[nf:])]
        if recompute:
            ctx.save_for_backward(q, k, v, coef, ln_w, ln_b, *tensors)
        else:
            ctx.saved, ctx.lw, ctx.coef = saved, lw, coef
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
            saved = _scan_forward(q, k, v, coef, lw, lb, tuple(tensors[:nf]), w0, starts,
                                  resets, eps, keep=True)[2]
        else:
            saved, lw, coef = ctx.saved, ctx.lw, ctx.coef
        assert saved is not None
        reverse = _Reverse(saved, lw, d_out, d_fast)
        for p in reversed(saved.passes):
            reverse.step(*p)
        d_q, d_k, d_v, d_coef, d_lw, d_lb, d_fast_in, d_w0 = reverse.result(coef)
        shape, *w0_shapes = ctx.shapes
        return (None, d_q, d_k, d_v, d_coef, _unrows(d_lw, b, shape), _unrows(d_lb, b, shape),
                *d_fast_in, *(_unrows(g, b, s) for g, s in zip(d_w0, w0_shapes, strict=True)))


class _Reverse:
    """The reverse of :func:`_scan_forward`, pass by pass, last first
    (:meth:`step`), then :meth:`result`: the gradients of q, k, v, coef
    (G, R, ...), ln_w and ln_b (R, hd), the incoming fast weights and W0
    (rows).

    A pass is reversed at once: its queries' rows (the apply) and its keys'
    rows (the inner step, reversed from ``U = dL/dW'``, the updated weights'
    gradient) share each product with W. What does not carry the recursion
    and is only hd wide is done for every timestep at once.
    """

    def __init__(self, saved: _Saved, lw: Tensor, d_out: Tensor, d_fast: Sequence[Tensor],
                 ) -> None:
        g, rows, n, hd = d_out.shape
        self.saved, self.lw, self.d_out, self.n = saved, lw, d_out, n
        with_k = sorted((p for p in saved.passes if p[1] is not None), key=lambda p: p[1] or 0)
        with_q = sorted((p for p in saved.passes if p[0] is not None), key=lambda p: p[0] or 0)
        k_side = [p[4] if p[0] is None else p[4].tail(n) for p in with_k]
        inner = [p[5] for p in with_k]
        assert all(i is not None for i in inner)
        self.x_k = torch.stack([f.x for f in k_side])
        self.x_q = torch.stack([p[4].x if p[1] is None else p[4].x[:, :n] for p in with_q])
        self.e = torch.stack([i.e for i in inner if i is not None])
        gx = torch.stack([i.gx for i in inner if i is not None])
        gz = torch.stack([i.gz for i in inner if i is not None])
        rs = torch.stack([f.rs for f in k_side])
        self.mu = torch.stack([f.mu for f in k_side]).unbind(0)
        self.rs = rs.unbind(0)
        # the inner LayerNorm's reverse: dZ2 = LNb(m2r dGz + nrgx t1 + cl lw LNb(dGz)) + rxd t2,
        # t1 = x . dGz, t2 = gz . dGz (each token's rows), from its gradient Gz = LNb(gx)
        self.m2r = (gx * self.x_k).mean(-1, keepdim=True).mul_(rs).neg_().unbind(0)
        nrs = rs * (-1.0 / hd)
        self.nrgx, self.rxd = (gx * nrs).unbind(0), (self.x_k * nrs).unbind(0)
        self.cll = (saved.cl * lw).unbind(0)
        self.xg = torch.stack([self.x_k, gz], -1).view(g, rows * n, hd, 2).unbind(0)
        self.do_lw = (d_out * lw).unbind(0)
        self.ones = {m: d_out.new_ones(rows, 1, m) for m in (n, 2 * n)}
        self.dw = [d.clone() for d in d_fast]  # then updated in place: each pass's own
        self.d_w0: list[Tensor] = [torch.zeros_like(d) for d in d_fast]
        self.d_q: list[Tensor] = [d_out] * g
        self.d_k: list[Tensor] = [d_out] * g
        self.n_gx: list[Tensor] = [d_out] * g

    def step(self, iq: int | None, ik: int | None, w: FastWeights, inp: Tensor, f: _Pass,
             inner: _Inner | None) -> None:
        """Reverse one pass (``self.dw``, the gradient of its output weights,
        becomes that of its input weights)."""
        n = self.n
        u1, v1 = self.dw[0], self.dw[1]
        u2, v2 = (self.dw[2], self.dw[3]) if len(self.dw) == 4 else (u1, v1)
        parts = [] if iq is None else [self.do_lw[iq]]
        ks = f if iq is None else f.tail(n)
        n_gz1 = n_ga = t12 = None
        if ik is not None:  # the inner step's reverse, up to the LayerNorm's input
            assert inner is not None
            k = self.saved.k[ik]
            if ks.a is not None and ks.dphi is not None:
                n_gz1 = torch.baddbmm(v1, k, u1, beta=-1, alpha=-1)
                n_ga = n_gz1 * ks.dphi
                n_gz = torch.baddbmm(v2, ks.a, u2, beta=-1, alpha=-1).baddbmm_(n_ga, w[2])
            else:
                n_gz = torch.baddbmm(v1, k, u1, beta=-1, alpha=-1)
            t12 = torch.bmm(n_gz.view(-1, 1, n_gz.shape[-1]), self.xg[ik]).view(*n_gz.shape[:2], 2)
            self.n_gx[ik] = _ln_backward(n_gz, ks.z2, self.mu[ik], self.rs[ik])
            parts.append((self.m2r[ik] * n_gz).addcmul_(self.nrgx[ik], t12[..., :1])
                         .addcmul_(self.n_gx[ik], self.cll[ik]))
        zb = _ln_backward(parts[0] if len(parts) == 1 else torch.cat(parts, 1), f.z2, f.mu, f.rs)
        if ik is not None and t12 is not None:
            zb[:, -n:].addcmul_(self.rxd[ik], t12[..., 1:])
        y = zb
        if f.dphi is not None:  # back through the hidden layer
            y = torch.bmm(zb, w[2].mT)
            if inner is not None:  # (an in-place bmm into a strided view loops over rows)
                y[:, -n:].sub_(torch.bmm(inner.gz, u2.mT))
            y.mul_(f.dphi)
            if inner is not None and n_gz1 is not None and ks.z1 is not None \
                    and ks.e1 is not None:
                # Ga GELU''(Z1), with GELU''(z) = phi(z) (2 - z^2)
                d2 = torch.addcmul(_constants(zb)[3], ks.z1, ks.z1, value=-1)
                y[:, -n:].addcmul_(n_gz1, d2.mul_(inner.ga).mul_(ks.e1), value=_INV_SQRT_2PI)
        back = torch.bmm(y, w[0].mT)  # (R, M, hd)
        if iq is not None:
            self.d_q[iq] = back[:, :n]
        if ik is not None and inner is not None:
            self.d_k[ik] = torch.baddbmm(back[:, -n:], inner.gz1, u1.mT, alpha=-1)
        ones = self.ones[zb.shape[1]]
        u1.baddbmm_(inp.mT, y)
        v1.baddbmm_(ones, y)
        if f.a is not None:
            u2.baddbmm_(f.a.mT, zb)
            v2.baddbmm_(ones, zb)
            if inner is not None and n_ga is not None:
                u2.baddbmm_(n_ga.mT, inner.gz)
        if ik is not None and self.saved.resets[ik]:
            m = self.saved.starts[ik]
            self.d_w0 = [acc + torch.where(m, d, 0.0) for acc, d in zip(self.d_w0, self.dw,
                                                                          strict=True)]
            self.dw = [torch.where(m, 0.0, d) for d in self.dw]

    def result(self, coef: Tensor) -> tuple[Any, ...]:
        """The gradients, the hd-wide rest done for every timestep at once."""
        d_out, cl = self.d_out, self.saved.cl
        n_gx = torch.stack(self.n_gx)
        n_e = n_gx * cl
        n_gx_e = n_gx * self.e
        d_lb = d_out.sum((0, 2)) + n_e.sum((0, 2))
        d_lw = ((d_out * self.x_q).sum((0, 2)) + (n_e * self.x_k).sum((0, 2))
                + (n_gx_e * coef).sum((0, 2)).mul_(2.0))
        d_coef = (n_gx_e * self.lw).sum(-1, keepdim=True).mul_(2.0)
        return (torch.stack(self.d_q).add_(d_out), torch.stack(self.d_k).add_(n_e), n_e.neg(),
                d_coef, d_lw[:, None], d_lb[:, None], self.dw, self.d_w0)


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
        fast = tuple(state[name].reshape(rows, -1, state[name].shape[-1])
                     for name in self.state_names)  # biases (R, 1, d_out)
        starts = episode_start.t()[:, :, None].expand(t, b, nh).reshape(t, rows, 1, 1)
        resets = episode_start.any(0).tolist()
        slow = (self.ttt_norm_weight, self.ttt_norm_bias)
        w0 = tuple(self.w0)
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
                     for name, f in zip(self.state_names, fast, strict=True)}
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

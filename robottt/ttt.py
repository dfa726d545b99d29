"""The RoboTTT temporal layer: test-time training across timesteps (DESIGN 6).

It sits after the attention of each DiT block (:class:`ltbench.model.DiTBlock`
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
  ``torch.inference_mode`` with no graph.
- The state is a dict of tensors, batch first: the fast weights
  ``w1, b1[, w2, b2]`` and ``pos`` (int64, the timestep index the next
  timestep takes). Its size does not depend on elapsed time.
  :meth:`TTTLayer.initial_state` expands the learned ``W0`` (a view, so the
  first segment's loss reaches ``W0``); ``episode_start[b, t]`` resets row b
  to ``W0`` and its position to 0 before timestep t.
- Token sets (the paper's ablation), over one timestep's DiT sequence
  ``[registers (R), proprio (1), actions (H)]`` as
  :meth:`ltbench.model.PolicyModel.velocity` lays it out: ``"state"`` is the
  proprio token alone; ``"state+action"`` adds the H action tokens;
  ``"all"`` adds the R registers (the full model). Only the tokens of the
  set are projected, update the fast weights and are queried; the others
  get zero output (they still reach the layer's output through the next
  block's self-attention).
- The input is layer-normalised inside the layer (the DiT block hands over
  its un-normalised residual stream).
- Training loops over T inside the layer, all B and tokens at once per
  step; above ``checkpoint_group`` timesteps (default 16), each group of
  that many timesteps is recomputed in the backward pass
  (``torch.utils.checkpoint``), so autograd keeps only the fast weights at
  group boundaries instead of every ``W_t``.
- Q, K, V and output projections have no bias (as ttt-lm). Parameters per
  layer: ``4 d^2`` projections, ``n_heads (8 hd^2 + 5 hd)`` of ``W0`` (mlp;
  ``hd^2 + hd`` linear), ``d n_heads + n_heads`` inner learning rate, ``6 d``
  of LayerNorms: 25 540 at d 64, 4 heads (the figure GDN is matched to,
  ``baselines.gdn.ttt_layer_parameter_count``, leaves out the norms).
- Initialisation as ttt-lm: ``W0`` matrices normal(0, 0.02), biases zero,
  inner LN scale 1 and shift 0, the learning-rate projection normal(0, 0.02)
  with zero bias (so ``eta`` starts at 0.05).

The layer is serialised through ``ModelConfig.temporal``: ``"ttt-mlp-all"``
etc. (:func:`temporal_name`), read back by :func:`ttt_factory`.

Measured on the 2-core development machine, one torch thread, d 64, 4 heads:
one inference step of the layer (9 tokens) 0.60 / 0.62 / 0.60 ms at context
positions 16 / 1024 / 8192 (ratio 1.00; :func:`step_latency`); one inner
gradient (33 tokens) 0.36 ms analytic against 0.60 ms autograd
(:func:`inner_update_speed`). On a toy recall task (a sign shown at t = 0
only, to be reproduced at every step of 8), two blocks at d 32 reached 100 %
at t = 7 after 300 steps with either fast model; the memoryless model, 48 %.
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
from torch.utils.checkpoint import checkpoint

from ltbench.errors import ConfigError
from ltbench.model import ModelConfig

FAST_MODELS = ("mlp", "linear")
TOKEN_SETS = ("state", "state+action", "all")
BASE_LR = 0.1
ROPE_THETA = 10_000.0
INNER_LN_EPS = 1e-6
CHECKPOINT_GROUP = 16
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


def gelu_grad(z: Tensor) -> Tensor:
    """``d GELU / dz = Phi(z) + z * phi(z)``."""
    cdf = 0.5 * (1.0 + torch.erf(z * (1.0 / math.sqrt(2.0))))
    pdf = torch.exp(-0.5 * z * z) * (1.0 / math.sqrt(2.0 * math.pi))
    return cdf + z * pdf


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
    """
    z, inputs, pre = _inner(w, k)
    xhat, std = _normalise(z, eps)
    p = k + xhat * ln_w[:, None] + ln_b[:, None]
    g = 2.0 * coef[..., None] * (p - v)  # (B, nh, N, hd)
    gx = g * ln_w[:, None]
    gz = (gx - gx.mean(-1, keepdim=True) - xhat * (gx * xhat).mean(-1, keepdim=True)) / std
    layers = _layers(w)
    grads: list[Tensor] = []
    for i in reversed(range(len(layers))):
        grads[:0] = [inputs[i].transpose(-1, -2) @ gz, gz.sum(-2)]
        if i > 0:
            gz = (gz @ layers[i][0].transpose(-1, -2)) * gelu_grad(pre[i - 1])
    return tuple(grads)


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


def rope(x: Tensor, pos: Tensor, theta: float = ROPE_THETA) -> Tensor:
    """Rotate x (B, T, N, nh, hd) by the position pos (B, T) of its timestep
    (rotate-half pairing; angles computed in float64)."""
    hd = x.shape[-1]
    inv_freq = theta ** (-torch.arange(0, hd, 2, device=x.device, dtype=torch.float64) / hd)
    angles = pos.to(torch.float64)[:, :, None, None, None] * inv_freq  # (B, T, 1, 1, hd/2)
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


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

    def initial_state(self, batch: int, device: torch.device | str | None = None
                      ) -> dict[str, Tensor]:
        """``W0`` per batch row (an expanded view: differentiable w.r.t. ``W0``)
        and position 0."""
        dev = self.w0[0].device if device is None else torch.device(device)
        state = {name: p.to(dev).expand(batch, *p.shape)
                 for name, p in zip(self.state_names, self.w0, strict=True)}
        state["pos"] = torch.zeros(batch, dtype=torch.long, device=dev)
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
        xs = self.norm(x.index_select(2, self.token_index))  # (B, T, N, D)
        pos = positions(state["pos"], episode_start)  # (B, T)
        q = rope(self.q_proj(xs).view(b, t, n, nh, hd), pos, self.rope_theta)
        k = rope(self.k_proj(xs).view(b, t, n, nh, hd), pos, self.rope_theta)
        v = self.v_proj(xs).view(b, t, n, nh, hd)
        eta = self.base_lr * torch.sigmoid(self.lr_proj(xs))  # (B, T, N, nh)
        coef = (eta / (n * hd)).transpose(2, 3)  # (B, T, nh, N)
        q, k, v = (y.transpose(2, 3) for y in (q, k, v))  # (B, T, nh, N, hd)
        fast = tuple(state[name] for name in self.state_names)
        group = self.checkpoint_group or t
        recompute = torch.is_grad_enabled() and 0 < self.checkpoint_group < t
        outs = []
        for g0 in range(0, t, group):
            sl = slice(g0, g0 + group)
            args = (q[:, sl], k[:, sl], v[:, sl], coef[:, sl], episode_start[:, sl], *fast)
            res = (checkpoint(self._scan, *args, use_reentrant=False) if recompute
                   else self._scan(*args))
            outs.append(res[0])
            fast = tuple(res[1:])
        o = torch.cat(outs, 1).transpose(2, 3).reshape(b, t, n, d)  # (B, T, N, D)
        o = self.o_proj(self.post_norm(o))
        if n != n_tok:
            o = x.new_zeros(b, t, n_tok, d).index_copy(2, self.token_index, o)
        new_state = dict(zip(self.state_names, fast, strict=True))
        new_state["pos"] = pos[:, -1] + 1
        return o, new_state

    def _scan(self, q: Tensor, k: Tensor, v: Tensor, coef: Tensor, start: Tensor,
              *fast: Tensor) -> tuple[Tensor, ...]:
        """Update then apply over the G timesteps of q, k, v (B, G, nh, N, hd),
        coef (B, G, nh, N), start (B, G); returns (o (B, G, nh, N, hd), *fast)."""
        ln_w, ln_b = self.ttt_norm_weight, self.ttt_norm_bias
        w0 = tuple(self.w0)
        outs = []
        for i in range(q.shape[1]):
            reset = start[:, i]
            fast = tuple(torch.where(reset.view(-1, *[1] * (f.dim() - 1)), w[None], f)
                         for f, w in zip(fast, w0, strict=True))
            grads = inner_grad(fast, k[:, i], v[:, i], coef[:, i], ln_w, ln_b)
            fast = tuple(f - g for f, g in zip(fast, grads, strict=True))
            outs.append(fast_forward(fast, q[:, i], ln_w, ln_b))
        return (torch.stack(outs, 1), *fast)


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
    return TTTLayer(cfg.d_model, cfg.n_heads, cfg.registers + 1 + cfg.chunk,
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
def step_latency(positions: Sequence[int] = (16, 1024, 8192), d_model: int = 64,
                 n_heads: int = 4, tokens_per_step: int = 9, batch: int = 1,
                 fast_model: str = "mlp", repeats: int = 200, fill_chunk: int = 512,
                 seed: int = 0) -> dict[str, Any]:
    """Per-step inference latency of the layer alone at several context positions.

    For each position p the state after p timesteps is built (fed in chunks
    of ``fill_chunk``, under ``torch.inference_mode``); then one more
    timestep (T = 1) is timed from each of those states, the positions
    interleaved round-robin ``repeats`` times so that a drifting machine load
    hits them alike. Returns ``{"ms": {p: median ms}, "ratio": ms[last] /
    ms[first], "state_numel": {p: n}, ...}``.
    """
    torch.manual_seed(seed)
    layer = TTTLayer(d_model, n_heads, tokens_per_step, range(tokens_per_step),
                     fast_model=fast_model).eval()
    states: dict[int, dict[str, Tensor]] = {}
    times: dict[int, list[float]] = {p: [] for p in positions}
    with torch.inference_mode():
        for p in positions:
            state = layer.initial_state(batch)
            done = 0
            while done < p:
                t = min(fill_chunk, p - done)
                x = torch.randn(batch, t, tokens_per_step, d_model)
                start = torch.zeros(batch, t, dtype=torch.bool)
                start[:, 0] = done == 0
                _, state = layer(x, state, start)
                done += t
            states[p] = state
        x = torch.randn(batch, 1, tokens_per_step, d_model)
        start = torch.zeros(batch, 1, dtype=torch.bool)
        for r in range(repeats + 10):
            for p in positions:
                t0 = time.perf_counter()
                layer(x, states[p], start)
                if r >= 10:  # the first rounds warm up
                    times[p].append(time.perf_counter() - t0)
    ms = {p: 1e3 * statistics.median(ts) for p, ts in times.items()}
    numel = {p: state_numel(s) for p, s in states.items()}
    first, last = positions[0], positions[-1]
    return {"ms": ms, "ratio": ms[last] / ms[first], "state_numel": numel,
            "d_model": d_model, "n_heads": n_heads, "tokens_per_step": tokens_per_step,
            "batch": batch, "fast_model": fast_model, "threads": torch.get_num_threads()}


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

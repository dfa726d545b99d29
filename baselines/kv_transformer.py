"""KV transformer: causal attention across timesteps over a growing KV cache.

The latency reference (DESIGN 6 and 9): the shared DiT head with, after the
attention of every block, multi-head attention of each timestep's L tokens
over all tokens of the timesteps before it and of itself, within the same
episode. Unlike GDN and RoboTTT its inference state *grows*: the cache holds
the keys and values of every timestep of the current episode, and the cost of
a step grows with it. That is the point of the policy: ``ltbench bench`` uses
it to show that the latency measurement can see growth.

- Layer: pre-norm (LayerNorm), q, k, v projections d x d, attention with the
  model's heads, output projection d x d, no biases.
- Position: RoPE (theta 10000) on the timestep index within the episode; all
  tokens of a timestep share it, so attention scores depend on how many
  timesteps lie between a query and a key, never on absolute time.
- Causality: timestep t's tokens attend to every token of timesteps <= t of
  their episode, the current timestep's L tokens included; ``episode_start``
  hides everything before it.
- State: ``{"k": (B, P, L, D), "v": (B, P, L, D), "valid": (B, P)}`` holding
  the rotated keys and the values of the last P timesteps, right-aligned (the
  newest last); ``valid`` marks those of each environment's current episode,
  P is the longest such episode in the batch. The initial cache holds one
  empty slot, so a reset of some environments (``torch.where`` against the
  initial state) broadcasts over a cache of any length. Each environment
  attends over its own valid slots only, so its output does not depend on
  how long its neighbours' episodes are.
- ``max_context`` caps the timesteps one episode may hold; reaching past it
  raises :class:`~ltbench.core.errors.ConfigError` naming the limit.
- Cost: a step copies the cache to append its own keys and values (the state
  is never changed in place, since denoising passes reread the same one) and
  attends over every cached token, so its time and memory grow linearly with
  the filled prefix. Training through a long carried cache is costly too; the
  policy is a reference, not a contender.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from pathlib import Path
from typing import Any

import torch
from torch import Tensor, nn

from ltbench.core.errors import ConfigError
from ltbench.learning.learned import LearnedPolicy, build_policy
from ltbench.learning.model import DEFAULT_COMMIT, ModelConfig, rope

DEFAULT_MAX_CONTEXT = 8192
DEFAULT_REGISTERS = 16

Cache = dict[str, Tensor]
"""``{"k": (B, P, L, D), "v": (B, P, L, D), "valid": (B, P) bool}``."""


def episode_positions(n_cached: Tensor, episode_start: Tensor) -> Tensor:
    """Timestep index within the episode of each new timestep, (B, T).

    ``n_cached`` (B,) counts the timesteps of the current episode already in
    the cache; a timestep at or after a reset counts from that reset.
    """
    b, t = episode_start.shape
    steps = torch.arange(t, device=episode_start.device).expand(b, t)
    last = torch.cummax(torch.where(episode_start, steps, torch.full_like(steps, -1)), 1).values
    return torch.where(last >= 0, steps - last, n_cached[:, None] + steps)


class KVAttention(nn.Module):
    """The temporal layer (``ltbench.learning.model.TemporalLayer``):
    (B, T, L, D) -> (B, T, L, D)."""

    def __init__(self, d_model: int, n_heads: int, tokens: int,
                 max_context: int = DEFAULT_MAX_CONTEXT) -> None:
        super().__init__()
        if d_model % n_heads or (d_model // n_heads) % 2:
            raise ConfigError(f"Got {d_model} for `d_model` and {n_heads} for `n_heads`; need "
                              "an even head width d_model / n_heads (RoPE rotates pairs)")
        if max_context < 1 or tokens < 1:
            raise ConfigError(f"Got max_context={max_context}, tokens={tokens}; need >= 1")
        self.n_heads, self.tokens, self.max_context = n_heads, tokens, max_context
        self.norm = nn.LayerNorm(d_model)
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.o_proj = nn.Linear(d_model, d_model, bias=False)

    def initial_state(self, batch: int, device: torch.device | str,
                      start_step: Tensor | None = None) -> Cache:
        """An empty cache. RoPE here only sees position differences within
        the cache, so ``start_step`` changes nothing."""
        d, dtype = self.q_proj.weight.shape[0], self.q_proj.weight.dtype
        empty = torch.zeros(batch, 1, self.tokens, d, dtype=dtype, device=device)
        return {"k": empty, "v": empty.clone(),
                "valid": torch.zeros(batch, 1, dtype=torch.bool, device=device)}

    def filled_state(self, batch: int, steps: int) -> Cache:
        """A cache holding ``steps`` timesteps of random keys and values, for
        timing (:func:`ltbench.bench.policy.step_latency`): a step's cost
        depends on how many there are, not on what they hold."""
        d = self.q_proj.weight.shape[0]
        return {"k": torch.randn(batch, steps, self.tokens, d),
                "v": torch.randn(batch, steps, self.tokens, d),
                "valid": torch.ones(batch, steps, dtype=torch.bool)}

    def forward(self, x: Tensor, state: Cache, episode_start: Tensor) -> tuple[Tensor, Cache]:
        b, t, tok, d = x.shape  # (B, T, L, D)
        if tok != self.tokens:
            raise ConfigError(f"KVAttention built for {self.tokens} tokens per timestep, got {tok}")
        ids = episode_start.long().cumsum(1)  # (B, T) episode index, 0 = the cached one
        valid = torch.cat([state["valid"] & (ids[:, -1:] == 0), ids == ids[:, -1:]], 1)
        longest = int(valid.sum(1).max())
        if longest > self.max_context:
            raise ConfigError(
                f"an episode reached {longest} timesteps of context, past the KV cache's "
                f"max_context={self.max_context}; raise `max_context` (kv_transformer's "
                "make(..., max_context=N)) or use a policy whose state has a fixed size"
            )
        n_cached = state["valid"].sum(1)  # (B,)
        h = self.norm(x)
        shape = (b, t, tok, self.n_heads, d // self.n_heads)
        pos = episode_positions(n_cached, episode_start)
        q = rope(self.q_proj(h).reshape(shape), pos).reshape(b, t, tok, d)
        k = rope(self.k_proj(h).reshape(shape), pos).reshape(b, t, tok, d)
        v = self.v_proj(h)
        keys, values = torch.cat([state["k"], k], 1), torch.cat([state["v"], v], 1)
        first = keys.shape[1] - t - n_cached  # (B,) where each environment's episode begins
        out = torch.stack([self._attend(q[i], keys[i, int(first[i]):],
                                        values[i, int(first[i]):], ids[i]) for i in range(b)])
        keep = max(longest, 1)
        return self.o_proj(out), {"k": keys[:, -keep:], "v": values[:, -keep:],
                                  "valid": valid[:, -keep:]}

    def _attend(self, q: Tensor, keys: Tensor, values: Tensor, ids: Tensor) -> Tensor:
        """One environment: its T timesteps' queries q (T, L, D) over keys and
        values (n+T, L, D), its n cached timesteps then its own; ids (T,)."""
        t, tok, d = q.shape
        n = keys.shape[0] - t
        hd = d // self.n_heads
        key_ids = torch.cat([ids.new_zeros(n), ids])  # (n+T,)
        key_t = torch.arange(n + t, device=q.device)
        allowed = (key_ids[None] == ids[:, None]) & (key_t[None] <= n + key_t[:t, None])
        scores = torch.einsum("ihd,jhd->hij", q.reshape(t * tok, self.n_heads, hd) / math.sqrt(hd),
                              keys.reshape(-1, self.n_heads, hd))
        if not bool(allowed.all()):  # (H, T*L, (n+T)*L), masked per pair of timesteps
            scores = scores.view(self.n_heads, t, tok, n + t, tok).masked_fill(
                ~allowed[None, :, None, :, None], -math.inf).view_as(scores)
        o = torch.einsum("hij,jhd->ihd", scores.softmax(-1),
                         values.reshape(-1, self.n_heads, hd))  # (T*L, H, hd)
        return o.reshape(t, tok, d)


def kv_layer(cfg: ModelConfig, max_context: int = DEFAULT_MAX_CONTEXT) -> KVAttention:
    """The kv_transformer policy's temporal factory: one layer per DiT block."""
    return KVAttention(cfg.d_model, cfg.n_heads, cfg.tokens_per_timestep, max_context)


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None, model: dict[str, Any] | None = None,
         context_length: int = 64, max_context: int = DEFAULT_MAX_CONTEXT,
         commit: str = DEFAULT_COMMIT, **_: Any) -> LearnedPolicy:
    """The KV-cache reference policy: 16 registers unless ``model`` says otherwise.

    ``max_context`` (timesteps of one episode the cache may hold) must be at
    least ``context_length``; it has no weights, so a checkpoint loads under any.
    The policy's metadata says its memory is not constant.
    """
    if max_context < context_length:
        raise ConfigError(f"Got {max_context} for `max_context` and {context_length} for "
                          "`context_length`; need max_context >= context_length")
    config = {"registers": DEFAULT_REGISTERS, **(model or {}), "temporal": "kv_transformer"}
    policy = build_policy("kv_transformer", env, seed=seed, checkpoint=checkpoint,
                          num_envs=num_envs, config=config,
                          temporal_factory=functools.partial(kv_layer, max_context=max_context),
                          context_length=context_length, commit=commit)
    policy.metadata = dataclasses.replace(policy.metadata, constant_memory=False)
    return policy

"""The policy model every learned ltbench policy shares (DESIGN 6).

An observation encoder turns each timestep's observation into
vision-language (VL) tokens; a flow-matching DiT action head, in the style of
GR00T, denoises an action chunk from the timestep's proprio token, its noised
action tokens and optional register tokens, cross-attending to the VL tokens
and conditioned on the flow timestep through adaLN. After the attention of
each DiT block sits a pluggable *temporal layer*, gated by ``tanh(alpha)``
(alpha initialised to 0.001), which is the only thing the sequence policies
change: none for single-step and history, Gated DeltaNet, TTT.

Shapes in comments: B batch, T timesteps, H chunk length, L tokens of one
timestep's DiT sequence (registers, proprio, actions), M VL tokens, D width.

Flow matching (the paper's convention, tau = 1 is clean):
``x_tau = tau * A + (1 - tau) * eps``, target velocity ``A - eps``;
training samples ``tau = 0.999 * (1 - u)``, ``u ~ Beta(1.5, 1)``,
independently per action chunk (*sequence action forcing*) or once per
sequence (the ablation); inference integrates ``k`` Euler steps from noise
at ``tau = 0, 1/k, ..., (k-1)/k``.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import torch
from torch import Tensor, nn

from ltbench.core.errors import ConfigError
from ltbench.core.types import ACTION_DIM, CAMERAS, COMMITS

TAU_SCALE = 0.999
GATE_INIT = 0.001
DEFAULT_COMMIT = "noise"
STD_FLOOR = 0.01
"""Normalisation divides by at least this: a feature that never varies in
the training data (a resting part's quaternion, a parked arm) stays near 0
instead of amplifying rounding noise."""
RELATIVE_SCALE = 0.1
"""Metres per unit of the object-to-palm offsets the encoder adds."""
NORM_CLIP = 5.0
"""Normalised state features are clipped to +-this (an occluded part's
zero row, a pose far outside the training data)."""


@dataclass(frozen=True)
class ModelConfig:
    """Sizes and switches of the shared model; checked on construction."""

    d_model: int = 64
    n_blocks: int = 2
    n_heads: int = 4
    chunk: int = 4
    registers: int = 0
    n_objects: int = 3
    n_arms: int = 2
    proprio_dim: int = 9
    object_dim: int = 8
    instruction_buckets: int = 32
    cameras: tuple[str, ...] = ()
    image_size: int = 64
    n_stages: int = 0
    """> 0 feeds the privileged stage index as a VL token (the oracle)."""
    hidden_dim: int = 0
    """> 0 feeds the privileged ``hidden`` vector (the task's hidden state: Circuit's
    target, Pup Go Car's tightened screws) as a VL token: an upper bound that needs
    no memory at all."""
    history_gap: int = 0
    """> 0 adds the VL tokens of the frame this many steps back (history)."""
    denoise_steps: int = 4
    temporal: str = "none"

    def __post_init__(self) -> None:
        if self.d_model % self.n_heads:
            raise ConfigError(
                f"Got {self.d_model} for `d_model` and {self.n_heads} for `n_heads`; "
                "need d_model divisible by n_heads"
            )
        for name in ("n_blocks", "chunk", "denoise_steps", "n_heads"):
            if getattr(self, name) < 1:
                raise ConfigError(f"Got {getattr(self, name)} for `{name}`; need >= 1")
        for name in ("registers", "n_stages", "hidden_dim", "history_gap", "n_objects"):
            if getattr(self, name) < 0:
                raise ConfigError(f"Got {getattr(self, name)} for `{name}`; need >= 0")
        unknown = set(self.cameras) - set(CAMERAS)
        if unknown:
            raise ConfigError(f"unknown cameras {sorted(unknown)}; valid: {list(CAMERAS)}")

    @property
    def tokens_per_timestep(self) -> int:
        """L: the DiT tokens of one timestep (registers, proprio, action chunk),
        what a temporal layer sees per timestep."""
        return self.registers + 1 + self.chunk

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        return cls(**{**d, "cameras": tuple(d.get("cameras", ()))})


def instruction_features(texts: Sequence[str], buckets: int) -> Tensor:
    """A bag of hashed words (stable across processes), (N, buckets).

    Each distinct text is hashed once: a training batch repeats one
    instruction at every timestep, and hashing it per timestep cost a
    quarter of a tiny training step."""
    unique = list(dict.fromkeys(texts))
    bags = torch.zeros(len(unique), buckets)
    for i, text in enumerate(unique):
        for word in text.lower().replace(",", " ").split():
            bags[i, zlib.crc32(word.encode()) % buckets] += 1.0
    row = {text: i for i, text in enumerate(unique)}
    return bags[torch.tensor([row[text] for text in texts], dtype=torch.long)]


# --------------------------------------------------------------------- encoder
class Normalizer(nn.Module):
    """Per-feature mean and standard deviation of the training data.

    Saved with the weights (buffers), so a checkpoint normalises as it was
    trained. Identity until :meth:`fit`. Positions in this benchmark vary by
    centimetres; unnormalised, they reach the first layer 10 to 50 times
    smaller than its weights expect, and the head learns its conditioning
    far too slowly.
    """

    mean: Tensor
    std: Tensor

    def __init__(self, shape: tuple[int, ...], clip: float | None) -> None:
        super().__init__()
        self.clip = clip
        self.register_buffer("mean", torch.zeros(shape))
        self.register_buffer("std", torch.ones(shape))

    def fit(self, x: Tensor) -> None:
        """Statistics from samples ``x`` (N, *shape)."""
        x = x.reshape(-1, *self.mean.shape).double()
        self.mean.copy_(x.mean(0).float())
        self.std.copy_(x.std(0, unbiased=False).clamp(min=STD_FLOOR).float())

    def forward(self, x: Tensor) -> Tensor:
        z = (x.float() - self.mean) / self.std
        return z if self.clip is None else z.clamp(-self.clip, self.clip)

    def inverse(self, z: Tensor) -> Tensor:
        return z * self.std + self.mean


def relative_positions(objects: Tensor, proprio: Tensor) -> Tensor:
    """Each object's position relative to each palm, in units of ``RELATIVE_SCALE``.

    (N, n, 8) objects and (N, arms, 9) proprio -> (N, n, 3 * arms); zero for
    an object no camera sees. Where to move is a difference of two
    positions; handed to the object tokens directly, the head need not learn
    to subtract across tokens (a regressor through this encoder reached a
    held-out error on Relay's next move of 0.036 with them, 0.043 without,
    after 1,000 steps; predicting the mean gives 0.081).
    """
    rel = objects[:, :, None, :3].float() - proprio[:, None, :, :3].float()  # (N, n, arms, 3)
    rel = (rel / RELATIVE_SCALE).clamp(-NORM_CLIP, NORM_CLIP)
    visible = objects[:, :, -1:].float()  # (N, n, 1)
    return rel.flatten(2) * visible


class SmallCNN(nn.Module):
    """One camera image -> one token: three strided convolutions and a pool."""

    def __init__(self, d: int) -> None:
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.GELU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.GELU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.GELU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(32, d),
        )

    def forward(self, rgb: Tensor) -> Tensor:  # (N, h, w, 3) uint8 -> (N, D)
        return self.net(rgb.permute(0, 3, 1, 2).float() / 255.0)


class ObservationEncoder(nn.Module):
    """One timestep's observation -> VL tokens (N, M, D) and a proprio token (N, D)."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.cfg = cfg
        self.proprio = nn.Sequential(nn.Linear(cfg.n_arms * cfg.proprio_dim, d), nn.GELU(),
                                     nn.Linear(d, d))
        self.object = nn.Sequential(nn.Linear(cfg.object_dim + 3 * cfg.n_arms, d), nn.GELU(),
                                    nn.Linear(d, d))
        self.object_id = nn.Parameter(torch.randn(max(cfg.n_objects, 1), d) * 0.02)
        self.instruction = nn.Linear(cfg.instruction_buckets, d)
        self.phase = nn.Embedding(2, d)
        self.cnns = nn.ModuleDict({cam: SmallCNN(d) for cam in cfg.cameras})
        self.stage = nn.Embedding(cfg.n_stages, d) if cfg.n_stages else None
        self.hidden = nn.Linear(cfg.hidden_dim, d) if cfg.hidden_dim else None
        self.norm_proprio = Normalizer((cfg.n_arms * cfg.proprio_dim,), NORM_CLIP)
        self.norm_objects = Normalizer((max(cfg.n_objects, 1), cfg.object_dim), NORM_CLIP)

    def forward(self, obs: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        proprio = self.proprio(self.norm_proprio(obs["proprio"].flatten(1)))  # (N, D)
        phase = self.phase(obs["phase"].long())[:, None]  # (N, 1, D)
        tokens = [proprio[:, None], self.instruction(obs["instruction"])[:, None]]
        if self.cfg.n_objects:
            objects = torch.cat([self.norm_objects(obs["objects"]),
                                 relative_positions(obs["objects"], obs["proprio"])], dim=-1)
            tokens.append(self.object(objects) + self.object_id)  # (N, n, D)
        for cam, cnn in self.cnns.items():
            tokens.append(cnn(obs[f"rgb_{cam}"])[:, None])
        if self.stage is not None:
            tokens.append(self.stage(obs["stage"].long())[:, None])
        if self.hidden is not None:
            tokens.append(self.hidden(obs["hidden"].float())[:, None])
        return torch.cat(tokens, dim=1) + phase, proprio


# ------------------------------------------------------------------ temporal
class TemporalLayer(Protocol):
    """What a temporal layer provides (DESIGN 6; POPGym's memory-core contract).

    ``forward`` runs over the time axis: it takes the DiT tokens of T
    consecutive timesteps and the state entering the first, honours
    ``episode_start`` (the state is reset to its initial value there), and
    returns its output (to be gated and added) and the state after the last.
    The state's size must not depend on T.

    ``initial_state``'s ``start_step`` (B,) is the timestep index, since the
    episode's start, of each row's first timestep: a training sequence cut
    from the middle of an episode starts from the initial state but at its
    true step. A layer that counts timesteps (the TTT layer's RoPE index)
    starts its count there; one that does not ignores it.
    """

    def initial_state(self, batch: int, device: torch.device,
                      start_step: Tensor | None = None) -> Any: ...

    def __call__(self, x: Tensor, state: Any, episode_start: Tensor) -> tuple[Tensor, Any]: ...


ROPE_THETA = 10_000.0


def rope(x: Tensor, pos: Tensor, theta: float = ROPE_THETA,
         angle_dtype: torch.dtype | None = None) -> Tensor:
    """Rotary embedding of the timestep index for a temporal layer: ``x``
    (B, T, L, heads, head_dim) rotated by ``pos`` (B, T), the position of its
    timestep (rotate-half pairing), the angles computed in ``angle_dtype``
    (default ``x``'s: the KV cache; RoboTTT's layer asks for float64)."""
    hd = x.shape[-1]
    dtype = angle_dtype or x.dtype
    inv_freq = theta ** (-torch.arange(0, hd, 2, device=x.device, dtype=dtype) / hd)
    angles = pos.to(dtype)[:, :, None, None, None] * inv_freq  # (B, T, 1, 1, hd/2)
    cos, sin = angles.cos().to(x.dtype), angles.sin().to(x.dtype)
    x1, x2 = x[..., : hd // 2], x[..., hd // 2:]
    return torch.cat([x1 * cos - x2 * sin, x1 * sin + x2 * cos], dim=-1)


def timestep_embedding(tau: Tensor, d: int) -> Tensor:
    """Sinusoidal embedding of the flow timestep in [0, 1], (N,) -> (N, d)."""
    half = d // 2
    freqs = torch.exp(-math.log(10_000.0) * torch.arange(half, device=tau.device) / half)
    angles = 1000.0 * tau[:, None].float() * freqs[None]
    return torch.cat([angles.sin(), angles.cos()], dim=1)


class DiTBlock(nn.Module):
    """adaLN-zero block: self-attention, cross-attention to VL, the gated
    temporal layer, then an MLP."""

    def __init__(self, cfg: ModelConfig, temporal: nn.Module | None) -> None:
        super().__init__()
        d = cfg.d_model
        self.norm1 = nn.LayerNorm(d, elementwise_affine=False)
        self.attn = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.norm2 = nn.LayerNorm(d, elementwise_affine=False)
        self.cross = nn.MultiheadAttention(d, cfg.n_heads, batch_first=True)
        self.norm3 = nn.LayerNorm(d, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(d, 4 * d), nn.GELU(), nn.Linear(4 * d, d))
        self.modulation = nn.Linear(d, 6 * d)
        nn.init.zeros_(self.modulation.weight)
        nn.init.zeros_(self.modulation.bias)
        self.temporal = temporal
        self.alpha = nn.Parameter(torch.full((d,), GATE_INIT)) if temporal is not None else None

    def forward(self, x: Tensor, vl: Tensor, cond: Tensor, bt: tuple[int, int],
                state: Any, episode_start: Tensor) -> tuple[Tensor, Any]:
        # x (N, L, D) with N = B*T; vl (N, M, D); cond (N, D)
        shift1, scale1, gate1, shift3, scale3, gate3 = self.modulation(cond)[:, None].chunk(6, -1)
        h = self.norm1(x) * (1 + scale1) + shift1
        x = x + gate1 * self.attn(h, h, h, need_weights=False)[0]
        h = self.norm2(x)
        x = x + self.cross(h, vl, vl, need_weights=False)[0]
        if self.temporal is not None:
            assert self.alpha is not None
            b, t = bt
            seq = x.reshape(b, t, *x.shape[1:])  # (B, T, L, D)
            out, state = self.temporal(seq, state, episode_start)
            x = x + (torch.tanh(self.alpha.float()) * out.float()).to(x.dtype).reshape(x.shape)
        h = self.norm3(x) * (1 + scale3) + shift3
        return x + gate3 * self.mlp(h), state


# ---------------------------------------------------------------- the model
class PolicyModel(nn.Module):
    """Encoder + flow-matching DiT head with optional temporal layers."""

    def __init__(self, cfg: ModelConfig, temporal_factory: Any = None) -> None:
        super().__init__()
        self.cfg = cfg
        d = cfg.d_model
        self.encoder = ObservationEncoder(cfg)
        self.frame = nn.Parameter(torch.zeros(2, d)) if cfg.history_gap else None
        self.action_in = nn.Linear(ACTION_DIM, d)
        self.action_pos = nn.Parameter(torch.randn(cfg.chunk, d) * 0.02)
        self.registers = nn.Parameter(torch.randn(cfg.registers, d) * 0.02)
        self.tau_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(
            DiTBlock(cfg, temporal_factory(cfg) if temporal_factory else None)
            for _ in range(cfg.n_blocks)
        )
        self.norm_out = nn.LayerNorm(d)
        self.action_out = nn.Linear(d, ACTION_DIM)
        self.norm_action = Normalizer((ACTION_DIM,), None)
        """The head works on normalised actions: flow-matching noise is
        N(0, 1), and an action dimension that moves by 0.2 would otherwise
        be a faint signal under it."""

    def fit_normalization(self, proprio: Tensor, objects: Tensor | None, actions: Tensor) -> None:
        """Set the state and action statistics from training data:
        ``proprio`` (N, arms, 9), ``objects`` (N, n, 8), ``actions`` (N, 16)."""
        self.encoder.norm_proprio.fit(proprio.flatten(1))
        if objects is not None and self.cfg.n_objects:
            self.encoder.norm_objects.fit(objects)
        self.norm_action.fit(actions)

    # ---- temporal state
    def initial_state(self, batch: int, start_step: Tensor | None = None) -> list[Any]:
        """Each block's temporal state (``None`` without one); ``start_step``
        as :class:`TemporalLayer` says."""
        device = self.action_pos.device
        return [_initial(block, batch, device, start_step) for block in self.blocks]

    @property
    def has_temporal(self) -> bool:
        return any(b.temporal is not None for b in self.blocks)

    # ---- encoding
    def encode(self, obs: dict[str, Tensor], episode_start: Tensor) -> tuple[Tensor, Tensor]:
        """Observations (B, T, ...) -> VL tokens (B*T, M, D) and proprio tokens (B*T, D).

        With ``history_gap`` the VL tokens of the frame ``gap`` steps back (never
        before the episode's start) are appended.
        """
        b, t = obs["proprio"].shape[:2]
        flat = {k: v.reshape(b * t, *v.shape[2:]) for k, v in obs.items()}
        vl, q = self.encoder(flat)
        if self.frame is not None:
            idx = history_index(episode_start, self.cfg.history_gap)  # (B, T)
            seq = vl.reshape(b, t, *vl.shape[1:])
            past = torch.gather(seq, 1, idx[:, :, None, None].expand_as(seq))
            vl = torch.cat([seq + self.frame[0], past + self.frame[1]], dim=2)
            vl = vl.reshape(b * t, *vl.shape[2:])
        return vl, q

    def velocity(self, vl: Tensor, q: Tensor, noisy: Tensor, tau: Tensor, bt: tuple[int, int],
                 states: list[Any], episode_start: Tensor) -> tuple[Tensor, list[Any]]:
        """Predicted velocity for noised chunks (B*T, H, 16) at flow times tau (B*T,)."""
        n = noisy.shape[0]
        cond = self.tau_mlp(timestep_embedding(tau, self.cfg.d_model))  # (N, D)
        tokens = [self.registers.expand(n, -1, -1), q[:, None],
                  self.action_in(noisy) + self.action_pos]
        x = torch.cat(tokens, dim=1)  # (N, L, D)
        new_states = []
        for block, state in zip(self.blocks, states, strict=True):
            x, state = block(x, vl, cond, bt, state, episode_start)
            new_states.append(state)
        a = x[:, -self.cfg.chunk:]
        return self.action_out(self.norm_out(a)), new_states

    # ---- training
    def loss(self, obs: dict[str, Tensor], actions: Tensor, action_mask: Tensor,
             loss_mask: Tensor, episode_start: Tensor, states: list[Any] | None = None,
             shared_tau: bool = False, generator: torch.Generator | None = None,
             ) -> tuple[Tensor, list[Any]]:
        """Sequence flow-matching loss over (B, T) timesteps; returns the loss
        and the temporal state after the last timestep."""
        b, t, h, a = actions.shape
        states = self.initial_state(b) if states is None else states
        vl, q = self.encode(obs, episode_start)
        tau = sample_tau((b, 1) if shared_tau else (b, t), generator, actions.device)
        tau = tau.expand(b, t).reshape(b * t)
        target_a = self.norm_action(actions.reshape(b * t, h, a))
        eps = torch.randn(target_a.shape, generator=generator, device=actions.device)
        noisy = tau[:, None, None] * target_a + (1 - tau[:, None, None]) * eps
        v, states = self.velocity(vl, q, noisy, tau, (b, t), states, episode_start)
        err = ((v - (target_a - eps)) ** 2).mean(-1)  # (N, H)
        am = action_mask.reshape(b * t, h).float()
        per_step = (err * am).sum(-1) / am.sum(-1).clamp(min=1.0)  # (N,)
        lm = loss_mask.reshape(b * t).float() * (am.sum(-1) > 0).float()
        return (per_step * lm).sum() / lm.sum().clamp(min=1.0), states

    # ---- inference
    @torch.inference_mode()
    def sample(self, obs: dict[str, Tensor], states: list[Any], episode_start: Tensor,
               generator: torch.Generator | None = None, commit: str = DEFAULT_COMMIT,
               noise: Tensor | None = None, commit_noise: Tensor | None = None,
               ) -> tuple[Tensor, list[Any]]:
        """The last timestep of obs (B, T, ...) -> chunk (B, H, 16), new state.

        T is 1, or 2 for the history model (the earlier frame, then the
        current one). Denoising passes read the temporal state without
        keeping its update;
        the state carried forward comes from one more pass over fresh
        noise at tau = 0 (``commit="noise"``; ``commit_noise`` (B, H, 16),
        else drawn from ``generator``) or over the final chunk at tau =
        0.999 (``"clean"``), or from the last denoising pass (``"last"``);
        see :data:`COMMITS`. ``noise`` (B, H, 16) is the starting point
        (else drawn from ``generator``), so each environment can bring its
        own.
        """
        if commit not in COMMITS:
            raise ConfigError(f"commit must be one of {COMMITS}, got {commit!r}")
        b, t = obs["proprio"].shape[:2]
        vl, q = self.encode(obs, episode_start)
        vl = vl.reshape(b, t, *vl.shape[1:])[:, -1]
        q = q.reshape(b, t, -1)[:, -1]
        episode_start = episode_start[:, -1:]
        x = noise.to(q.device) if noise is not None else torch.randn(
            b, self.cfg.chunk, ACTION_DIM, generator=generator, device=q.device)
        k = self.cfg.denoise_steps
        new = states
        for i in range(k):
            tau = torch.full((b,), i / k, device=q.device)
            v, new = self.velocity(vl, q, x, tau, (b, 1), states, episode_start)
            x = x + v / k
        if self.has_temporal and commit == "clean":
            tau = torch.full((b,), TAU_SCALE, device=q.device)
            _, new = self.velocity(vl, q, x, tau, (b, 1), states, episode_start)
        elif self.has_temporal and commit == "noise":
            z = commit_noise.to(q.device) if commit_noise is not None else torch.randn(
                b, self.cfg.chunk, ACTION_DIM, generator=generator, device=q.device)
            tau = torch.zeros(b, device=q.device)
            _, new = self.velocity(vl, q, z, tau, (b, 1), states, episode_start)
        return self.norm_action.inverse(x), new


def _initial(block: nn.Module, batch: int, device: torch.device,
             start_step: Tensor | None) -> Any:
    temporal: Any = getattr(block, "temporal", None)
    if temporal is None:
        return None
    if start_step is None:
        return temporal.initial_state(batch, device)
    return temporal.initial_state(batch, device, start_step=start_step)


def sample_tau(shape: tuple[int, ...], generator: torch.Generator | None,
               device: torch.device) -> Tensor:
    """``tau = 0.999 * (1 - u)``, ``u ~ Beta(1.5, 1)`` (inverse CDF: u = r^(1/1.5))."""
    r = torch.rand(shape, generator=generator, device=device)
    u = r ** (1.0 / 1.5)
    return TAU_SCALE * (1.0 - u)


def history_index(episode_start: Tensor, gap: int) -> Tensor:
    """For each (b, t), the index ``max(t - gap, start of t's episode)``."""
    b, t = episode_start.shape
    steps = torch.arange(t, device=episode_start.device).expand(b, t)
    start = torch.where(episode_start, steps, torch.zeros_like(steps))
    start = torch.cummax(start, dim=1).values
    return torch.maximum(steps - gap, start)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def to_tensors(obs: dict[str, Any], buckets: int, device: torch.device | str = "cpu",
               ) -> dict[str, Tensor]:
    """A numpy observation batch (B, T, ...) -> tensors, instruction hashed."""
    import numpy as np

    out: dict[str, Tensor] = {}
    for key, value in obs.items():
        if key == "instruction":
            continue
        arr = np.asarray(value)
        out[key] = torch.as_tensor(arr, device=device)
        if arr.dtype.kind == "f":
            out[key] = out[key].float()
    texts = obs["instruction"]
    b, t = out["proprio"].shape[:2]
    flat = [s for row in texts for s in (row if isinstance(row, list | tuple) else [row] * t)]
    out["instruction"] = instruction_features(flat, buckets).reshape(b, t, buckets).to(device)
    return out


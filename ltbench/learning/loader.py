"""The sequence loader for training (sequence training, video imitation, DAgger Distillation).

A training sequence is a contiguous sub-trajectory of up to ``context_length``
timesteps of one episode (or, in pairing mode, a whole demonstration-video
episode followed by a sub-trajectory of a robot episode of the same
configuration). Each timestep ``t`` carries the action-chunk target
``A_t = a_t .. a_{t+H-1}`` (``H = chunk_size``), taken from the episode, so
a chunk may reach past the end of the sequence but never past the end of
its episode. The targets of an expert episode collected with action noise
are the noise-free expert actions it recorded (``expert_action``), not the
noisy ones it executed: the noise makes the demonstrations visit states off
the expert's path, and the label there is the way back.

Masks (every array is padding-safe: padded entries are zeros / ``False``):

- ``valid[b, t]``: a real timestep (``False`` on padding after a sequence
  shorter than ``context_length``).
- ``action_mask[b, t, h]``: ``actions[b, t, h]`` is a real target: the chunk
  has not run past its episode's end, the step is not a demonstration-video
  step, and, in the ``distillation`` and ``dagger_standard`` modes, it is
  not one of the robot's own DAgger actions (a correction chunk that runs
  into a robot stretch keeps only its correction entries).
- ``loss_mask[b, t]``: timestep ``t`` gets a flow-matching loss. ``False`` on
  padding and on demonstration-video steps (``phase == 1``) in every mode;
  for DAgger episodes (kind ``dagger``) the ``mode`` decides:
  ``"full"`` keeps every step, ``"distillation"`` (DAgger Distillation)
  keeps the robot's steps in the sequence as context but masks their loss,
  ``"dagger_standard"`` (standard DAgger) drops the robot's steps: each
  maximal run of correction steps becomes its own sequence source, starting
  a fresh context, and ``"relabel"`` (DAgger as Ross et al. define it)
  keeps every step with the expert's action there as its target (the
  recorded ``expert_action``), the robot's own actions only as context.
  Expert episodes keep their loss in every mode.
- ``episode_start[b, t]``: a temporal layer resets its state here: the first
  step of each sequence. A paired video and robot episode form one context
  (as in a one-shot episode), so the robot part does not start a new one;
  its first step is where ``obs["phase"]`` turns from 1 to 0.

Observations: every array key of the stored observation, ``(B, T, ...)``;
float64 arrays become float32, images stay uint8, ``phase`` and ``stage``
int64. ``obs["instruction"]`` is a list of ``B`` strings (the robot
episode's, for a paired sequence). ``stage`` is the rubric's stage from the
per-step infos.

Sampling is seeded and deterministic: :meth:`SequenceLoader.sample` draws
``batch_size`` sequences (a source with probability proportional to its
length, then a uniform start); :meth:`SequenceLoader.epoch` tiles every
source with non-overlapping windows in a seeded shuffled order. numpy only:
the trainer converts to tensors.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from ltbench.core.errors import ConfigError, UnknownNameError
from ltbench.core.types import ACTION_DIM

MODES = ("full", "distillation", "dagger_standard", "relabel")

BoolArray = npt.NDArray[np.bool_]
IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float32]


@dataclass
class Episode:
    """One stored episode as training steps (the final observation dropped)."""

    obs: dict[str, np.ndarray]
    """Array observation keys, each ``(L, ...)``."""
    instruction: str
    actions: FloatArray
    """``(L, 16)`` float32."""
    stage: IntArray
    phase: IntArray
    is_correction: BoolArray
    kind: str = "expert"
    """``expert``, ``video`` or ``dagger`` (from the dataset)."""
    labels: FloatArray | None = None
    """``(L, 16)``: the expert's action at every step, where the dataset
    recorded it (DAgger rollouts, noisy demonstrations)."""
    config: int = 0
    seed: int = -1
    source: str = ""
    """The dataset id it came from."""
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.actions)
        for key, value in self.obs.items():
            if len(value) != n:
                raise ConfigError(f"observation {key!r} has {len(value)} steps, actions {n}")
        for name in ("stage", "phase", "is_correction"):
            if len(getattr(self, name)) != n:
                raise ConfigError(f"{name} has {len(getattr(self, name))} steps, actions {n}")
        if self.actions.ndim != 2 or self.actions.shape[1] != ACTION_DIM:
            raise ConfigError(f"actions must be (L, {ACTION_DIM}), got {self.actions.shape}")

    def __len__(self) -> int:
        return len(self.actions)

    @property
    def is_video(self) -> bool:
        return self.kind == "video"


@dataclass
class SequenceBatch:
    """A batch of training sequences (numpy; see the module docstring)."""

    obs: dict[str, Any]
    """key -> ``(B, T, ...)``; ``"instruction"`` -> list of ``B`` strings."""
    actions: FloatArray
    """``(B, T, H, 16)`` chunk targets."""
    action_mask: BoolArray
    """``(B, T, H)``."""
    loss_mask: BoolArray
    """``(B, T)``."""
    episode_start: BoolArray
    """``(B, T)``."""
    stage: IntArray
    """``(B, T)``."""
    valid: BoolArray
    """``(B, T)``."""
    start_step: IntArray | None = None
    """``(B,)``: the episode timestep of each sequence's first step (0 where
    the sequence starts its episode, or starts with a paired video). A
    temporal layer that counts timesteps since the episode's start (the TTT
    layer's RoPE index) starts its count there, as it would at inference."""

    @property
    def instruction(self) -> list[str]:
        return list(self.obs["instruction"])

    @property
    def batch_size(self) -> int:
        return int(self.valid.shape[0])

    @property
    def context_length(self) -> int:
        return int(self.valid.shape[1])


# ----------------------------------------------------------------- reading
def read_episodes(path: str | os.PathLike[str]) -> list[Episode]:
    """Every episode of a complete dataset written by ``ltbench collect`` or ``merge``."""
    from ltbench.data.datasets import iterate_raw, read_metadata, resolve_dataset

    folder = resolve_dataset(path)
    source = str(read_metadata(folder)["settings"]["dataset_id"])
    episodes = []
    for raw, meta in iterate_raw(folder):
        n = len(raw.actions)
        obs = {k: np.asarray(v)[:n] for k, v in raw.observations.items()
               if not isinstance(v, list)}
        instructions = raw.observations.get("instruction", [""])
        infos = raw.infos or {}
        config = meta.get("options", {}).get("config", meta.get("config", 0))
        kind = str(meta.get("kind", "expert"))
        actions = raw.actions
        labels = (np.asarray(infos["expert_action"][:n], np.float32)
                  if "expert_action" in infos else None)
        if kind == "expert" and labels is not None:
            actions = labels
        episodes.append(Episode(
            obs=obs, instruction=str(instructions[0]),
            actions=np.asarray(actions, np.float32),
            stage=np.asarray(infos["stage"][:n], np.int64),
            phase=np.asarray(infos["phase"][:n], np.int64),
            is_correction=np.asarray(infos["is_correction"][:n], bool),
            kind=kind, config=int(config), labels=labels,
            seed=int(meta.get("seed", -1)), source=str(meta.get("source", source)), meta=meta,
        ))
    return episodes


# ----------------------------------------------------------------- sources
@dataclass(frozen=True)
class _Source:
    """Steps ``[lo, hi)`` of an episode that sequences are cut from."""

    episode: int
    lo: int
    hi: int

    @property
    def length(self) -> int:
        return self.hi - self.lo


@dataclass(frozen=True)
class _Piece:
    """``length`` steps of a source from ``start`` (relative to ``lo``)."""

    source: _Source
    start: int
    length: int


def _runs(flags: BoolArray) -> list[tuple[int, int]]:
    """Maximal ``[lo, hi)`` runs of True."""
    padded = np.concatenate([[False], flags, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(padded))
    return [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


class SequenceLoader:
    """Seeded batches of training sequences from a list of episodes.

    ``pair_video=True`` builds every sequence from a demonstration-video
    episode (kind ``video``) followed by a robot episode of the same
    configuration; robot episodes whose configuration has no video are left
    out, and each video must be shorter than ``context_length``.
    """

    def __init__(
        self,
        episodes: Sequence[Episode],
        *,
        context_length: int,
        chunk_size: int,
        batch_size: int,
        mode: str = "full",
        pair_video: bool = False,
        seed: int = 0,
    ) -> None:
        if mode not in MODES:
            raise UnknownNameError("loader mode", mode, MODES)
        for name, value in (("context_length", context_length), ("chunk_size", chunk_size),
                            ("batch_size", batch_size)):
            if value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")
        if not episodes:
            raise ConfigError("the loader needs at least one episode")
        keys = {frozenset(e.obs) for e in episodes}
        if len(keys) != 1:
            listed = sorted(sorted(k) for k in keys)
            raise ConfigError(f"episodes have different observation keys: {listed}")
        self.episodes = list(episodes)
        self.T, self.H, self.B = int(context_length), int(chunk_size), int(batch_size)
        self.mode, self.pair_video = mode, pair_video
        self.seed = int(seed)
        self.rng = np.random.default_rng(seed)
        self._actions = [self._target_actions(e) for e in self.episodes]
        self._target_ok = [self._targets(e) for e in self.episodes]
        self._loss_ok = [self._target_ok[i] & (e.phase == 0) for i, e in enumerate(self.episodes)]
        robots = [i for i, e in enumerate(self.episodes) if not e.is_video]
        if pair_video:
            self._videos: dict[int, list[int]] = {}
            for i, e in enumerate(self.episodes):
                if e.is_video:
                    if len(e) >= self.T:
                        raise ConfigError(f"a video episode of {len(e)} steps leaves no room for "
                                          f"the robot episode in context length {self.T}")
                    self._videos.setdefault(e.config, []).append(i)
            robots = [i for i in robots if self.episodes[i].config in self._videos]
            if not robots:
                raise ConfigError("pairing needs video and robot episodes of a shared "
                                  "configuration; found none")
            self.sources = [s for i in robots for s in self._sources(i)]
        else:
            # A video alone has no loss anywhere: it enters only paired.
            self.sources = [s for i in robots for s in self._sources(i)]
        if not self.sources:
            raise ConfigError(f"no training steps in mode {mode!r} (no correction steps?)")
        lengths = np.array([s.length for s in self.sources], np.float64)
        self._weights = lengths / lengths.sum()
        self._epochs = 0

    # ----------------------------------------------------------- masks
    def _is_dagger_masked(self, e: Episode) -> bool:
        return e.kind == "dagger" and self.mode in ("distillation", "dagger_standard")

    def _target_actions(self, e: Episode) -> FloatArray:
        """Per step, the action a chunk target takes there."""
        if e.kind != "dagger" or self.mode != "relabel":
            return e.actions
        if e.labels is None:
            raise ConfigError(f"{e.source} (seed {e.seed}) records no expert actions; "
                              "mode 'relabel' needs a DAgger collection")
        return e.labels

    def _targets(self, e: Episode) -> BoolArray:
        """Per step: its action is a real training target."""
        ok = e.phase == 0
        if self._is_dagger_masked(e):
            ok = ok & e.is_correction
        return np.asarray(ok, bool)

    def _sources(self, i: int) -> list[_Source]:
        e = self.episodes[i]
        if len(e) == 0:
            return []
        if e.kind == "dagger" and self.mode == "dagger_standard":
            return [_Source(i, lo, hi) for lo, hi in _runs(e.is_correction)]
        return [_Source(i, 0, len(e))]

    # ---------------------------------------------------------- sampling
    def sample(self) -> SequenceBatch:
        """``batch_size`` random sequences (advances the loader's generator)."""
        return self._batch([self._draw(self.rng) for _ in range(self.B)])

    def __iter__(self) -> Iterator[SequenceBatch]:
        while True:
            yield self.sample()

    def epoch(self) -> Iterator[SequenceBatch]:
        """One pass over every source in non-overlapping windows, shuffled by
        ``(seed, epoch number)``; the last batch may be smaller."""
        rng = np.random.default_rng([self.seed, self._epochs])
        self._epochs += 1
        items: list[list[_Piece]] = []
        for source in self.sources:
            video = self._pick_video(source, rng) if self.pair_video else None
            room = self.T - (video.length if video is not None else 0)
            for start in range(0, source.length, room):
                piece = _Piece(source, start, min(room, source.length - start))
                items.append([video, piece] if video is not None else [piece])
        order = rng.permutation(len(items))
        for k in range(0, len(items), self.B):
            yield self._batch([items[j] for j in order[k:k + self.B]])

    def _draw(self, rng: np.random.Generator) -> list[_Piece]:
        source = self.sources[int(rng.choice(len(self.sources), p=self._weights))]
        video = self._pick_video(source, rng) if self.pair_video else None
        room = self.T - (video.length if video is not None else 0)
        n = min(room, source.length)
        start = int(rng.integers(0, source.length - n + 1))
        piece = _Piece(source, start, n)
        return [video, piece] if video is not None else [piece]

    def _pick_video(self, source: _Source, rng: np.random.Generator) -> _Piece:
        candidates = self._videos[self.episodes[source.episode].config]
        v = candidates[int(rng.integers(len(candidates)))]
        n = len(self.episodes[v])
        return _Piece(_Source(v, 0, n), 0, n)

    # ---------------------------------------------------------- assembly
    def _batch(self, rows: list[list[_Piece]]) -> SequenceBatch:
        B, T, H = len(rows), self.T, self.H
        first = self.episodes[0]
        obs: dict[str, Any] = {
            k: np.zeros((B, T, *v.shape[1:]), np.float32 if v.dtype == np.float64 else v.dtype)
            for k, v in first.obs.items()
        }
        actions = np.zeros((B, T, H, ACTION_DIM), np.float32)
        action_mask = np.zeros((B, T, H), bool)
        loss_mask = np.zeros((B, T), bool)
        episode_start = np.zeros((B, T), bool)
        stage = np.zeros((B, T), np.int64)
        valid = np.zeros((B, T), bool)
        start_step = np.zeros(B, np.int64)
        instructions = []
        offsets = np.arange(H)
        for b, pieces in enumerate(rows):
            t = 0
            for piece in pieces:
                src, e = piece.source, self.episodes[piece.source.episode]
                steps = np.arange(piece.length) + src.lo + piece.start  # episode indices
                window = slice(t, t + piece.length)
                for k in obs:
                    obs[k][b, window] = e.obs[k][steps]
                ix = steps[:, None] + offsets[None, :]  # (n, H)
                inside = ix < src.hi
                ix = np.minimum(ix, src.hi - 1)
                mask = inside & self._target_ok[src.episode][ix]
                targets = self._actions[src.episode]
                actions[b, window] = np.where(mask[..., None], targets[ix], 0.0)
                action_mask[b, window] = mask
                loss_mask[b, window] = self._loss_ok[src.episode][steps]
                stage[b, window] = e.stage[steps]
                valid[b, window] = True
                t += piece.length
            episode_start[b, 0] = True
            start_step[b] = pieces[0].source.lo + pieces[0].start
            instructions.append(self.episodes[pieces[-1].source.episode].instruction)
        obs["instruction"] = instructions
        return SequenceBatch(obs=obs, actions=actions, action_mask=action_mask,
                             loss_mask=loss_mask, episode_start=episode_start, stage=stage,
                             valid=valid, start_step=start_step)

    @classmethod
    def from_datasets(cls, paths: Sequence[str | os.PathLike[str]], **kwargs: Any
                      ) -> SequenceLoader:
        """A loader over the episodes of several datasets (e.g. videos and robot episodes)."""
        episodes = [e for p in paths for e in read_episodes(p)]
        return cls(episodes, **kwargs)

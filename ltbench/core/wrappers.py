"""Observation wrappers (they transform observations only; DESIGN 3.4).

:class:`FlattenForSB3` is the documented flattening wrapper that makes every
ltbench task usable with stable-baselines3, whose policies take one ``Box``
(or a flat ``Dict`` of ``Box`` es) and no text; :class:`StateFlattener` is
its flattening for a space alone, which the ``sb3`` policy applies to run a
model trained on the wrapper.
"""

from __future__ import annotations

import re
import zlib
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

INSTRUCTION_BUCKETS = 32
"""Buckets of the instruction's bag of hashed words."""
_WORD = re.compile(r"[a-z0-9]+")


def instruction_bag(text: str, buckets: int = INSTRUCTION_BUCKETS) -> np.ndarray:
    """The instruction as a bag of hashed words: ``(buckets,)`` float32 counts.

    Words are the lower-cased runs of letters and digits; a word counts in
    bucket ``zlib.crc32(word) % buckets``. CRC-32 is stable across processes
    and machines (Python's ``hash`` of a string is salted per process).
    """
    bag = np.zeros(buckets, np.float32)
    for word in _WORD.findall(text.lower()):
        bag[zlib.crc32(word.encode()) % buckets] += 1.0
    return bag


class FlattenForSB3(gym.ObservationWrapper[Any, np.ndarray, dict[str, Any]]):
    """Flatten an ltbench observation for stable-baselines3.

    ## Layout
    Without images (``obs_mode`` ``"state"`` or ``"privileged"``) the
    observation is one float32 ``Box``, the concatenation, in this order, of

    1. ``proprio.ravel()``: 2 arms x 9 (palm position, quaternion, finger
       opening, holding flag), left arm first;
    2. ``objects.ravel()`` when the task observes objects: n x 8 (position,
       quaternion, visible flag), in the task's documented object order;
    3. ``phase`` one-hot, 2 entries (robot, demonstration);
    4. ``instruction`` as a bag of hashed words, :data:`INSTRUCTION_BUCKETS`
       counts (see :func:`instruction_bag`);
    5. only in ``"privileged"`` mode: ``hidden`` (the task's hidden-state
       flags) then ``stage`` one-hot (one entry per stage).

    :attr:`state_layout` maps each of those names to its slice of the vector,
    so nothing has to be counted by hand.

    With images (``obs_mode`` ``"rgb"`` or ``"state+rgb"``) the observation
    is a ``Dict``: ``state`` (the vector above, for the keys present: in
    ``"rgb"`` mode there is no ``objects``) plus every ``rgb_<camera>`` image
    unchanged (uint8, height x width x 3, which SB3 transposes for its CNNs).

    The bounds of the ``Box`` are those of the wrapped space (counts of the
    instruction bag are bounded by the most words the instruction can hold).
    """

    def __init__(self, env: gym.Env[dict[str, Any], Any],
                 buckets: int = INSTRUCTION_BUCKETS) -> None:
        super().__init__(env)
        self.flattener = StateFlattener(env.observation_space, buckets)
        self.buckets = self.flattener.buckets
        self.image_keys = self.flattener.image_keys
        self.state_layout = self.flattener.state_layout
        self.observation_space = self.flattener.observation_space

    def flatten_state(self, obs: dict[str, Any]) -> np.ndarray:
        """The state vector of one observation (a new float32 array)."""
        return self.flattener.flatten_state(obs)

    def observation(self, observation: dict[str, Any]) -> Any:
        return self.flattener.flatten(observation)


class StateFlattener:
    """:class:`FlattenForSB3`'s flattening for an observation space alone (no
    environment): what the ``sb3`` policy applies to a model trained on the
    wrapper (:func:`ltbench.core.policy.load_sb3`)."""

    def __init__(self, source: spaces.Space[Any], buckets: int = INSTRUCTION_BUCKETS) -> None:
        if not isinstance(source, spaces.Dict):
            raise TypeError(f"FlattenForSB3 needs a Dict observation space, got {source}")
        self.buckets = int(buckets)
        self.image_keys = tuple(k for k in source.spaces if k.startswith("rgb_"))
        lows: list[np.ndarray] = []
        highs: list[np.ndarray] = []
        self.state_layout: dict[str, slice] = {}
        start = 0
        for name, low, high in self._parts(source.spaces):
            self.state_layout[name] = slice(start, start + low.size)
            start += low.size
            lows.append(low.ravel())
            highs.append(high.ravel())
        self.state_space = spaces.Box(np.concatenate(lows).astype(np.float32),
                                      np.concatenate(highs).astype(np.float32), dtype=np.float32)
        self.observation_space: spaces.Space[Any] = (
            spaces.Dict({"state": self.state_space,
                         **{k: source.spaces[k] for k in self.image_keys}})
            if self.image_keys else self.state_space)

    def _parts(self, src: dict[str, spaces.Space[Any]]) -> list[
        tuple[str, np.ndarray, np.ndarray]
    ]:
        """(name, low, high) of each block of the state vector, in order."""
        parts: list[tuple[str, np.ndarray, np.ndarray]] = []
        for key in ("proprio", "objects"):
            if key in src:
                box = src[key]
                assert isinstance(box, spaces.Box)
                parts.append((key, box.low, box.high))
        parts.append(("phase", *_one_hot_bounds(src["phase"])))
        text = src["instruction"]
        max_words = (text.max_length + 1) // 2 if isinstance(text, spaces.Text) else 1024
        parts.append(("instruction", np.zeros(self.buckets),
                      np.full(self.buckets, float(max_words))))
        if "hidden" in src:
            box = src["hidden"]
            assert isinstance(box, spaces.Box)
            parts.append(("hidden", box.low, box.high))
        if "stage" in src:
            parts.append(("stage", *_one_hot_bounds(src["stage"])))
        return parts

    def flatten_state(self, obs: dict[str, Any]) -> np.ndarray:
        """The state vector of one observation (a new float32 array)."""
        blocks = []
        for name, sl in self.state_layout.items():
            if name in ("phase", "stage"):
                one_hot = np.zeros(sl.stop - sl.start, np.float32)
                one_hot[int(obs[name])] = 1.0
                blocks.append(one_hot)
            elif name == "instruction":
                blocks.append(instruction_bag(str(obs[name]), self.buckets))
            else:
                blocks.append(np.asarray(obs[name], np.float32).ravel())
        return np.concatenate(blocks)

    def flatten(self, observation: dict[str, Any]) -> Any:
        """One observation as the wrapper gives it: the vector, or ``state`` and the images."""
        state = self.flatten_state(observation)
        if not self.image_keys:
            return state
        return {"state": state, **{k: np.array(observation[k]) for k in self.image_keys}}


def _one_hot_bounds(space: spaces.Space[Any]) -> tuple[np.ndarray, np.ndarray]:
    if not isinstance(space, spaces.Discrete) or int(space.start) != 0:
        raise TypeError(f"expected a Discrete space starting at 0, got {space}")
    n = int(space.n)
    return np.zeros(n), np.ones(n)

"""History: the current frame plus one earlier frame (``gap`` steps back).

The earlier frame's VL tokens are appended to the current ones with a frame
embedding; before the episode has ``gap`` steps, the first frame stands in.
Memory is two frames, whatever the episode's length.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ltbench.learning.learned import LearnedPolicy, build_policy

DEFAULT_GAP = 4


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None,
         model: dict[str, Any] | None = None, gap: int = DEFAULT_GAP, **_: Any) -> LearnedPolicy:
    return build_policy("history", env, seed=seed, checkpoint=checkpoint, num_envs=num_envs,
                        config={**(model or {}), "history_gap": gap}, context_length=gap + 1)

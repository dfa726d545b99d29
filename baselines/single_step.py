"""Single-step: the shared DiT head on the current observation alone, no registers.

The GR00T-style baseline; memoryless by construction (context length 1).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ltbench.learning.learned import LearnedPolicy, build_policy


def make(env: Any = None, *, seed: int | None = None, checkpoint: str | Path | None = None,
         num_envs: int | None = None,
         model: dict[str, Any] | None = None, registers: int = 0, **_: Any) -> LearnedPolicy:
    """``registers > 0`` gives the paper's "single-step + registers" ablation."""
    return build_policy("single_step", env, seed=seed, checkpoint=checkpoint, num_envs=num_envs,
                        config={"registers": registers, **(model or {})})

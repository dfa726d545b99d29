"""Peak training memory of one batch, for every registered learned policy alike.

:func:`training_memory` builds the policy through the registry (its ``make``
at the ``tiny`` model sizes; a KV cache sized to hold the context), runs one
training step's loss and backward on random tensors shaped as the loader's,
and reads the process's peak resident memory. Linux only (it resets and
reads ``/proc/self``'s peak), and each case wants a fresh process, which
:func:`peak_training_memory` gives it.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

WARMUP_STEPS = 40
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": "65536", "MALLOC_TRIM_THRESHOLD_": "0"}
"""glibc settings for the measuring process: large blocks are mapped and
freed memory is returned at once, so that resident memory follows the live
allocations instead of the allocator's cache."""
TINY = {"d_model": 64, "n_blocks": 2, "chunk": 4, "registers": 4}


def fake_batch(cfg: Any, b: int, t: int, seed: int) -> dict[str, Any]:
    """Random training tensors of ``b`` sequences of ``t`` timesteps, shaped as
    :func:`ltbench.learning.train.batch_tensors` makes them for the model config ``cfg``."""
    import torch

    g = torch.Generator().manual_seed(seed)
    start = torch.zeros(b, t, dtype=torch.bool)
    start[:, 0] = True
    obs = {
        "proprio": torch.randn(b, t, cfg.n_arms, cfg.proprio_dim, generator=g),
        "objects": torch.randn(b, t, cfg.n_objects, cfg.object_dim, generator=g),
        "phase": torch.zeros(b, t, dtype=torch.long),
        "instruction": torch.zeros(b, t, cfg.instruction_buckets),
    }
    if cfg.n_stages:
        obs["stage"] = torch.zeros(b, t, dtype=torch.long)
    if cfg.hidden_dim:
        obs["hidden"] = torch.zeros(b, t, cfg.hidden_dim)
    return {"obs": obs, "actions": torch.randn(b, t, cfg.chunk, 16, generator=g),
            "action_mask": torch.ones(b, t, cfg.chunk, dtype=torch.bool),
            "loss_mask": torch.ones(b, t, dtype=torch.bool), "episode_start": start}


def _rss_kib(field_name: str) -> int:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field_name + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"/proc/self/status has no {field_name} (needs Linux)")


def training_memory(context: int, segment: int, batch: int = 2,
                    model: dict[str, Any] | None = None, seed: int = 0,
                    policy: str = "robottt") -> dict[str, Any]:
    """Peak resident memory of one training batch of ``context`` timesteps.

    MiB above the level before the step (after a short warm-up step): the
    loss and its backward with truncated BPTT over ``segment`` timesteps
    (0: full BPTT), on random tensors shaped as the loader's, for the
    registered learned ``policy`` at the tiny sizes (``model`` overrides
    them). Run it in a fresh process, as :func:`peak_training_memory` does."""
    import torch

    from ltbench.core.errors import ConfigError
    from ltbench.core.policy import make_policy
    from ltbench.learning.learned import LearnedPolicy
    from ltbench.learning.train import TrainConfig, sequence_loss

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    learned = make_policy(policy, None, model={**TINY, **(model or {})}, max_context=context)
    if not isinstance(learned, LearnedPolicy):
        raise ConfigError(f"policy {policy!r} is not a learned policy: it has no training")
    net, cfg = learned.model.train(), learned.model.cfg
    data = fake_batch(cfg, batch, context, seed)
    train_cfg = TrainConfig(segment=segment)
    # a warm-up step (checkpointed groups included), so that first-call
    # allocations are not counted as the step's
    warm = fake_batch(cfg, batch, WARMUP_STEPS, seed + 1)
    sequence_loss(net, warm, train_cfg, torch.Generator().manual_seed(seed))
    net.zero_grad(set_to_none=True)
    del warm
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak (VmHWM) to now
    base = _rss_kib("VmRSS")
    sequence_loss(net, data, train_cfg, torch.Generator().manual_seed(seed))
    peak = _rss_kib("VmHWM")
    return {"context": context, "segment": segment, "batch": batch, "policy": policy,
            "peak_mib": (peak - base) / 1024.0, "model": {**TINY, **(model or {})}}


def peak_training_memory(cases: Sequence[tuple[int, int]] = ((1024, 64), (8192, 64),
                                                             (1024, 0), (2048, 0)),
                         batch: int = 2, model: dict[str, Any] | None = None,
                         policy: str = "robottt") -> list[dict[str, Any]]:
    """:func:`training_memory` for each ``(context, segment)``, each in a
    fresh Python process (with :data:`MALLOC_ENV`) so that no allocator
    cache carries over."""
    out = []
    for context, segment in cases:
        code = ("import json, sys; from ltbench.bench.memory import training_memory; "
                "print(json.dumps(training_memory(*json.loads(sys.argv[1]))))")
        args = json.dumps([context, segment, batch, model, 0, policy])
        res = subprocess.run([sys.executable, "-c", code, args], capture_output=True, text=True,
                             check=True, env={**os.environ, **MALLOC_ENV})
        out.append(json.loads(res.stdout.strip().splitlines()[-1]))
    return out

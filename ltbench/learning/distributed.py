"""Data-parallel training under ``torchrun``: the process group and rank helpers.

``torchrun --nproc_per_node N`` starts N copies of a command and gives each
``RANK``, ``LOCAL_RANK``, ``WORLD_SIZE``, ``MASTER_ADDR`` and
``MASTER_PORT``. :func:`init_from_env` joins them into one process group
(gloo: the trainer runs on the CPU); without those variables, or with a
world of one, it does nothing and every helper here answers as a single
process would (rank 0 of 1), so the same code runs with or without
``torchrun``.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from datetime import timedelta

import torch
import torch.distributed as dist

BACKEND = "gloo"
"""The trainer keeps its tensors on the CPU, which only gloo reduces."""
TIMEOUT_S = 4 * 3600.0
"""How long a collective waits for the slowest rank: the others wait in a
barrier while rank 0 collects the demonstrations, which at ``small`` takes
far longer than torch's default 30 minutes on a laptop."""


def env_world_size() -> int:
    """The world size ``torchrun`` announced (1 without it)."""
    return int(os.environ.get("WORLD_SIZE", "1"))


def init_from_env(backend: str = BACKEND, timeout_s: float = TIMEOUT_S) -> bool:
    """Join the ``torchrun`` process group once; True when training is distributed."""
    if dist.is_available() and not dist.is_initialized() and env_world_size() > 1:
        dist.init_process_group(backend, timeout=timedelta(seconds=timeout_s))
    return is_distributed()


def is_distributed() -> bool:
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's rank: the group's once joined, else ``$RANK``, else 0."""
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank()
    return int(os.environ.get("RANK", "0"))


def world_size() -> int:
    if dist.is_available() and dist.is_initialized():
        return dist.get_world_size()
    return 1


def is_main() -> bool:
    """Rank 0: the one process that writes checkpoints and shows progress."""
    return rank() == 0


def barrier() -> None:
    if is_distributed():
        dist.barrier()


@contextlib.contextmanager
def main_first() -> Iterator[None]:
    """Rank 0 runs the block first, the others after it finished (a cache that
    rank 0 fills and the others then find complete)."""
    if not is_main():
        barrier()
    yield
    if is_main():
        barrier()


def mean_over_ranks(value: float) -> float:
    """The mean of a scalar over all ranks (the value itself when not distributed)."""
    if not is_distributed():
        return value
    t = torch.tensor([value], dtype=torch.float64)
    dist.all_reduce(t)
    return float(t.item()) / dist.get_world_size()


def same_on_all_ranks(value: int, what: str) -> int:
    """``value``, after checking every rank holds the same one (else ``RuntimeError``)."""
    if not is_distributed():
        return value
    t = torch.tensor([value, -value], dtype=torch.int64)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    hi, lo = int(t[0]), -int(t[1])
    if hi != lo:
        raise RuntimeError(f"ranks disagree on {what}: from {lo} to {hi}; every rank must see "
                           "the same files (train into a directory all ranks share)")
    return value

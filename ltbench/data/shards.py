"""Episode shards: one file per finished episode while a collection runs.

A shard is an ``.npz`` of the episode's arrays under flat ``group/key``
names (``observations/proprio``, ``infos/stage``, ``actions``, ...) and its
metadata as JSON (``__meta__``), written atomically (a temporary file,
flushed, then renamed): a killed collection (:mod:`ltbench.data.collect`)
resumes from the shards on disk, and the Minari dataset is built from them
once every episode is there (:func:`ltbench.data.datasets.publish`).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any

import numpy as np


def hash_arrays(arrays: dict[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for key in sorted(arrays):
        a = np.ascontiguousarray(arrays[key])
        h.update(key.encode())
        h.update(f"{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def shard_path(folder: Path, index: int) -> Path:
    return folder / f"{index:07d}.npz"


def write_shard(folder: Path, index: int, arrays: dict[str, np.ndarray],
                 meta: dict[str, Any]) -> None:
    """Write one episode atomically: a temporary file, flushed, then renamed."""
    folder.mkdir(parents=True, exist_ok=True)
    final = shard_path(folder, index)
    tmp = folder / f".{final.name}.{os.getpid()}.tmp"
    with open(tmp, "wb") as f:
        members: dict[str, Any] = {"__meta__": np.array(json.dumps(meta)), **arrays}
        np.savez(f, **members)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, final)


def read_shard(path: Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    with np.load(path, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(str(arrays.pop("__meta__")))
    return arrays, meta


def read_shard_meta(path: Path) -> dict[str, Any]:
    with np.load(path, allow_pickle=False) as z:
        meta: dict[str, Any] = json.loads(str(z["__meta__"]))
    return meta


def done_shards(folder: Path, episodes: int) -> list[int]:
    """Indices with a readable shard (an unreadable one is deleted)."""
    done = []
    for i in range(episodes):
        path = shard_path(folder, i)
        if not path.exists():
            continue
        try:
            read_shard_meta(path)
        except (OSError, ValueError, KeyError):
            path.unlink()
            continue
        done.append(i)
    return done

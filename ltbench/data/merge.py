"""Pooling datasets: ``ltbench merge`` (the paper's DAgger pool is two
collections, one per base policy, merged) and a sweep's training pools
(demonstrations with perturbed or DAgger episodes)."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import ConfigError, DatasetError
from ltbench.core.seeds import COLLECTION_SEED_START, COLLECTION_SEED_STOP, EVAL_SEED_START
from ltbench.data.datasets import (
    DATASET_VERSION,
    NAMESPACE,
    STAGING,
    dataset_path,
    dataset_provenance,
    iterate_raw,
    publish,
    read_metadata,
    resolve_dataset,
)


def merge_datasets(sources: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str],
                   name: str = "dagger-pool", log: Callable[[str], None] | None = None) -> Path:
    """Pool complete datasets of one task, split and observation layout into one.

    The paper's DAgger pool is two collections (one per base policy) merged:
    episodes keep their metadata (``policy`` names the base policy) and gain
    ``source`` (their dataset id). Written as ``ltbench/<task>/<name>-<split>-v0``.
    """
    import ltbench

    if len(sources) < 2:
        raise ConfigError(f"merge needs at least two datasets, got {len(sources)}")
    if not re.fullmatch(r"[-\w]+", name):
        raise ConfigError(f"a dataset name may hold letters, digits, '-' and '_'; got {name!r}")
    folders = [resolve_dataset(s) for s in sources]
    metas = [read_metadata(f) for f in folders]
    first = metas[0]
    for folder, meta in zip(folders[1:], metas[1:], strict=True):
        for key in ("env_id", "env_kwargs", "split"):
            if meta[key] != first[key]:
                raise DatasetError(f"cannot merge {folder}: its {key} {meta[key]!r} differs from "
                                   f"{first[key]!r} of {folders[0]}")
    ids = [str(m["settings"]["dataset_id"]) for m in metas]
    dataset_id = (f"{NAMESPACE}/{first['env_id'].removeprefix(NAMESPACE + '/')}/"
                  f"{name}-{first['split']}-v{DATASET_VERSION}")
    out = Path(out)
    if (dataset_path(out, dataset_id) / "data").exists():
        raise DatasetError(f"{dataset_path(out, dataset_id)} exists; delete it or choose another "
                           "--out or --name")

    def episodes() -> Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]]:
        for folder, source in zip(folders, ids, strict=True):
            for episode, meta in iterate_raw(folder):
                yield _raw_to_shard(episode, meta, source)


    steps = sum(int(m["steps"]) for m in metas)
    corrections = sum(int(m["correction_steps"]) for m in metas)
    kinds = {m["kind"] for m in metas}
    merged = {
        "kind": kinds.pop() if len(kinds) == 1 else "mixed", "env_id": first["env_id"],
        "env_kwargs": first["env_kwargs"], "split": first["split"],
        "seed_range": None, "collection_seed_range": [COLLECTION_SEED_START, COLLECTION_SEED_STOP],
        "eval_seed_start": EVAL_SEED_START,
        "configs": sorted({c for m in metas for c in m["configs"]}),
        "policy": sorted({str(m["policy"]) for m in metas}), "sources": metas,
        "steps": steps, "correction_steps": corrections,
        "correction_fraction": corrections / max(steps, 1),
        "content_sha256": hashlib.sha256("".join(m["content_sha256"] for m in metas).encode())
        .hexdigest(),
        "settings": {"dataset_id": dataset_id, "merged": ids},
        "algorithm": "ltbench-merge", "description": f"merge of {', '.join(ids)}",
        **dataset_provenance(),
    }
    env = ltbench.make(first["env_id"], **first["env_kwargs"])
    staging = out / STAGING / (dataset_id.replace("/", "__") + ".merge")
    try:
        path = publish(dataset_id, out, staging, env, episodes(), merged)
    finally:
        env.close()
        shutil.rmtree(staging, ignore_errors=True)
        with contextlib.suppress(OSError):
            (out / STAGING).rmdir()
    if log is not None:
        log(f"merged {len(folders)} datasets ({steps} steps, correction fraction "
            f"{merged['correction_fraction']:.3f}) into {path}")
    return path


def _raw_to_shard(episode: Any, meta: dict[str, Any], source: str) -> tuple[
        dict[str, np.ndarray], dict[str, Any]]:
    arrays: dict[str, np.ndarray] = {}
    for key, value in episode.observations.items():
        arrays[f"observations/{key}"] = (np.array(value) if isinstance(value, list)
                                         else np.asarray(value))
    for key, value in (episode.infos or {}).items():
        arrays[f"infos/{key}"] = np.asarray(value)
    arrays["actions"] = np.asarray(episode.actions)
    arrays["rewards"] = np.asarray(episode.rewards)
    arrays["terminations"] = np.asarray(episode.terminations)
    arrays["truncations"] = np.asarray(episode.truncations)
    config = meta.get("options", {}).get("config", meta.get("config", 0))
    return arrays, {**meta, "config": int(config), "seed": int(meta["seed"]),
                    "source": meta.get("source", source)}

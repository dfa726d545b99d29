"""Minari datasets on disk (HDF5 backend): where one lives under a datasets
root, its ``ltbench`` metadata, its episodes, publishing one built from
episode shards (:mod:`ltbench.data.shards`) in one rename, and upgrading
the env entry points that datasets collected before 0.1.1 recorded.

A dataset id reads ``ltbench/<task>/<name>-<split>-v0``; with
``MINARI_DATASETS_PATH=ROOT``, ``minari.load_dataset(dataset_id)`` loads the
dataset at ``ROOT/<dataset id>``. A dataset counts once its metadata says
``complete`` (:func:`read_metadata`).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ltbench.core.errors import DatasetError

NAMESPACE = "ltbench"
STAGING = ".ltbench-partial"
"""The folder under a datasets root where collections and merges build
their datasets before the rename that publishes them."""
DATASET_VERSION = 0
_SHARD_CHUNK = 16
"""Episodes added to the Minari storage per write while a dataset is built."""


# ------------------------------------------------------------------ finding
def dataset_path(out: str | os.PathLike[str], dataset_id: str) -> Path:
    """Where a dataset lives under a Minari datasets root (``data/`` inside)."""
    return Path(out) / dataset_id


def find_datasets(root: str | os.PathLike[str]) -> list[Path]:
    """Every dataset folder (holding ``data/metadata.json``) under ``root``."""
    root = Path(root)
    if (root / "data" / "metadata.json").exists():
        return [root]
    return sorted(p.parent.parent for p in root.glob("**/data/metadata.json")
                  if STAGING not in p.parts)


def resolve_dataset(path: str | os.PathLike[str]) -> Path:
    """A dataset folder from itself, its ``data/`` folder, or a root holding one."""
    p = Path(path)
    if p.name == "data" and (p / "metadata.json").exists():
        p = p.parent
    found = find_datasets(p) if p.exists() else []
    if len(found) != 1:
        listed = ", ".join(map(str, found))
        what = "no dataset" if not found else f"{len(found)} datasets ({listed})"
        raise DatasetError(f"{path}: {what}; give one dataset's folder")
    return found[0]


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The ``ltbench`` metadata of a complete dataset (raises if incomplete)."""
    folder = resolve_dataset(path)
    doc = json.loads((folder / "data" / "metadata.json").read_text())
    meta = doc.get("ltbench")
    if not isinstance(meta, dict) or not meta.get("complete"):
        raise DatasetError(f"{folder} is not a complete ltbench dataset")
    if int(doc.get("total_episodes", -1)) != int(meta["episodes"]):
        raise DatasetError(f"{folder} holds {doc.get('total_episodes')} episodes, its metadata "
                           f"says {meta['episodes']}: incomplete")
    return dict(meta)


# ------------------------------------------------------------- publishing
@contextlib.contextmanager
def _datasets_root(root: Path) -> Iterator[None]:
    old = os.environ.get("MINARI_DATASETS_PATH")
    os.environ["MINARI_DATASETS_PATH"] = str(root)
    try:
        yield
    finally:
        if old is None:
            os.environ.pop("MINARI_DATASETS_PATH", None)
        else:
            os.environ["MINARI_DATASETS_PATH"] = old


def publish(
    dataset_id: str, out: Path, build: Path, env: Any,
    episodes: Iterator[tuple[dict[str, np.ndarray], dict[str, Any]]], ltbench_meta: dict[str, Any],
) -> Path:
    """Build a Minari dataset in ``build`` and move it to ``out`` in one rename."""
    import minari

    if build.exists():
        shutil.rmtree(build)
    build.mkdir(parents=True)
    dataset: Any = None
    metas: list[dict[str, Any]] = []
    pending: list[Any] = []

    def flush() -> None:
        nonlocal dataset
        if not pending:
            return
        if dataset is None:
            with _datasets_root(build), warnings.catch_warnings():
                warnings.filterwarnings("ignore", message=".*(author_email|eval_env).*")
                dataset = minari.create_dataset_from_buffers(
                    dataset_id, list(pending), env=env, algorithm_name=ltbench_meta["algorithm"],
                    author="ltbench collect", author_email="",
                    code_permalink=f"ltbench {ltbench_meta['ltbench_version']} "
                                   f"({ltbench_meta['code_revision']})",
                    description=ltbench_meta["description"], jpeg_encoding=False,
                )
        else:
            dataset.storage.update_episodes(list(pending))
        pending.clear()

    for arrays, meta in episodes:
        pending.append(_buffer(arrays, meta, len(metas)))
        metas.append(_episode_attrs(meta))
        if len(pending) >= _SHARD_CHUNK:
            flush()
    flush()
    assert dataset is not None, "no episodes to publish"
    dataset.storage.update_episode_metadata(metas, range(len(metas)))
    dataset.storage.update_metadata({"ltbench": {**ltbench_meta, "episodes": len(metas),
                                                 "complete": True}})
    built = build / dataset_id
    final = dataset_path(out, dataset_id)
    final.parent.mkdir(parents=True, exist_ok=True)
    _copy_namespace_metadata(build, out, dataset_id)
    os.replace(built, final)
    return final


def _episode_attrs(meta: dict[str, Any]) -> dict[str, Any]:
    keep = ("config", "kind", "policy", "score", "success", "steps", "stages", "corrections",
            "interventions", "sha256", "source")
    return {k: meta[k] for k in keep if k in meta}


def _copy_namespace_metadata(build: Path, out: Path, dataset_id: str) -> None:
    parts = dataset_id.split("/")[:-1]
    for depth in range(1, len(parts) + 1):
        src = build.joinpath(*parts[:depth], "namespace_metadata.json")
        dst = out.joinpath(*parts[:depth], "namespace_metadata.json")
        if src.exists() and not dst.exists():
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, dst)


def _buffer(arrays: dict[str, np.ndarray], meta: dict[str, Any], episode_id: int) -> Any:
    from minari.data_collector import EpisodeBuffer

    observations: dict[str, Any] = {}
    infos: dict[str, np.ndarray] = {}
    for key, value in arrays.items():
        group, _, name = key.partition("/")
        if group == "observations":
            observations[name] = [str(v) for v in value] if value.dtype.kind == "U" else value
        elif group == "infos":
            infos[name] = value
    options = {"config": int(meta["config"])}
    return EpisodeBuffer(
        id=episode_id, seed=int(meta["seed"]), options=options, observations=observations,
        actions=arrays["actions"], rewards=list(arrays["rewards"]),
        terminations=list(arrays["terminations"]), truncations=list(arrays["truncations"]),
        infos=infos,
    )


def dataset_provenance() -> dict[str, str]:
    """:func:`ltbench.core.results.provenance` without the host's name: a dataset is
    shared, and where it was collected is nobody's business."""
    from ltbench.core.results import provenance

    return {k: v for k, v in provenance().items() if k != "hostname"}


# ------------------------------------------------------------------ reading
def episode_metadata(folder: Path) -> list[dict[str, Any]]:
    from minari.dataset.minari_storage import MinariStorage

    storage = MinariStorage.read(folder / "data")
    return [dict(m) for m in storage.get_episode_metadata(range(storage.total_episodes))]


def iterate_raw(path: str | os.PathLike[str]) -> Iterator[tuple[Any, dict[str, Any]]]:
    """``(minari EpisodeData, episode metadata)`` for each episode of a complete dataset."""
    import minari

    folder = resolve_dataset(path)
    read_metadata(folder)
    dataset = minari.MinariDataset(folder / "data")
    metas = list(dataset.storage.get_episode_metadata(dataset.episode_indices))
    for episode, meta in zip(dataset.iterate_episodes(), metas, strict=True):
        yield episode, _plain(meta)


def _plain(value: Any) -> Any:
    """numpy scalars (as h5py returns attributes) as Python values, recursively."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    return value.item() if isinstance(value, np.generic) else value


# ----------------------------------------------------------------- upgrade
OLD_ROOTS = ("envs", "baselines", "robottt", "leaderboard")
"""The top-level names ltbench's plugins were installed under before 0.1.1,
when they moved under ``ltbench`` (``envs.relay:RelayEnv`` is now
``ltbench.envs.relay:RelayEnv``)."""


def upgrade_entry_points(root: str | os.PathLike[str]) -> list[Path]:
    """Rewrite the env entry point that Minari recorded in every dataset under
    ``root`` from a pre-0.1.1 top-level name to its name under ``ltbench``, so
    that ``recover_environment()`` builds the task again. Returns the
    datasets it changed (a dataset already upgraded is left alone)."""
    changed = []
    for meta_path in sorted(Path(root).rglob("data/metadata.json")):
        doc = json.loads(meta_path.read_text())
        spec = json.loads(doc["env_spec"]) if isinstance(doc.get("env_spec"), str) else {}
        entry = str(spec.get("entry_point") or "")
        if entry.split(".")[0] not in OLD_ROOTS:
            continue
        spec["entry_point"] = f"ltbench.{entry}"
        doc["env_spec"] = json.dumps(spec)
        tmp = meta_path.with_name(meta_path.name + ".tmp")
        tmp.write_text(json.dumps(doc))
        os.replace(tmp, meta_path)
        changed.append(meta_path.parent.parent)
    return changed

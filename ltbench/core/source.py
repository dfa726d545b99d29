"""The source files behind a cache key: the packages' ``.py`` files, found by
the packages' import names wherever they are installed (an editable
install maps ``ltbench.envs`` to the ``envs/`` folder)."""

from __future__ import annotations

import hashlib
import importlib.util
from collections.abc import Mapping, Sequence
from pathlib import Path

from ltbench.core.errors import ConfigError


def package_folder(package: str) -> Path:
    """The folder ``package`` is imported from; a package that is not there is
    an error, never a silently smaller hash."""
    found = importlib.util.find_spec(package)
    locations = list(found.submodule_search_locations or []) if found is not None else []
    if not locations:
        raise ConfigError(f"cannot find the package {package!r} to hash its source")
    return Path(locations[0])


def source_files(packages: Sequence[str], top_only: Sequence[str] = (),
                 names: Mapping[str, Sequence[str]] | None = None,
                 ) -> list[tuple[str, Path]]:
    """``(package/relative/path.py, file)`` for every ``.py`` file under each
    package's folder (only its own top level for ``top_only``; only ``names``
    of it where given), sorted: the files a cache key hashes
    (:func:`ltbench.experiments.sweep.versions.code_version`, ``plan_code_version``,
    :func:`ltbench.learning.pipeline.data_version`)."""
    out = []
    for package in packages:
        root = package_folder(package)
        if names and package in names:
            files = [root / n for n in names[package]]
        else:
            files = sorted(root.glob("*.py") if package in top_only else root.rglob("*.py"))
        out += [(f"{package}/{f.relative_to(root)}", f) for f in files]
    return out


def source_hash(packages: Sequence[str], top_only: Sequence[str] = (),
                names: Mapping[str, Sequence[str]] | None = None) -> str:
    """A sha256 of :func:`source_files` (each file's label and bytes), hex."""
    h = hashlib.sha256()
    for label, f in source_files(packages, top_only, names):
        h.update(f"{label}\0".encode())
        h.update(f.read_bytes())
    return h.hexdigest()

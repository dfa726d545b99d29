"""The versions in the sweep's cache keys: :func:`code_version` (ltbench's
version, a hash of the source that can change a checkpoint and the versions
of the libraries that can) keys every
:class:`~ltbench.experiments.sweep.spec.Training`; :func:`plan_code_version`
keys the cached expert-prefix plans."""

from __future__ import annotations

import hashlib
from functools import cache

TRAINING_CODE = ("ltbench.core", "ltbench.learning", "ltbench.data", "ltbench.envs",
                 "ltbench.baselines", "ltbench.robottt")
"""The packages whose source can change a checkpoint (and ``ltbench/__init__.py``),
hashed file by file into :func:`code_version`; evaluation, experiments,
reporting, the bench and the command line cannot."""
LIBRARIES = ("torch", "numpy", "mujoco", "gymnasium")
"""Libraries whose version is part of :func:`code_version`: a checkpoint
trained under another version of one of them is trained anew."""


@cache
def code_version() -> str:
    """ltbench's version and a hash of the source that can change a checkpoint
    (every ``.py`` file of :data:`TRAINING_CODE`, by its path inside its
    package's folder: :func:`ltbench.core.source.source_files`) and of the
    :data:`LIBRARIES`' versions."""
    import importlib.metadata

    import ltbench
    from ltbench.core.source import source_hash

    h = hashlib.sha256(source_hash(("ltbench", *TRAINING_CODE), top_only=("ltbench",)).encode())
    for lib in LIBRARIES:
        try:
            h.update(f"{lib}=={importlib.metadata.version(lib)}\0".encode())
        except importlib.metadata.PackageNotFoundError:
            h.update(f"{lib} missing\0".encode())
    return f"{ltbench.__version__}+{h.hexdigest()[:12]}"


@cache
def plan_code_version() -> str:
    """A hash of the source that decides an expert-prefix plan: the envs
    (their experts), the decision finding and the plan itself."""
    from ltbench.core.source import source_hash

    return source_hash(("ltbench.envs", "ltbench.evaluation"),
                       names={"ltbench.evaluation": ("aliasing.py", "decisions.py",
                                                     "takeover.py")})[:12]

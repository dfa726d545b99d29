"""A leaderboard submission: a folder with ``submission.toml``, its code and weights.

``submission.toml`` (every field required unless marked optional)::

    name = "single-step, tiny"                 # 1 to 100 characters, shown on the board
    authors = ["Ada Lovelace"]                 # at least one
    contact = "ada@example.org"
    license = "Apache-2.0"
    entry_point = "policy:make"                # module:factory, the module in this folder
    weights = ["weights/relay.safetensors"]    # safetensors files in this folder ([] for none)
    context_length = 1                         # claimed timesteps of history the policy uses
    compute = "3 CPU-minutes of training"      # a note on the compute it took
    control_hz = 5                             # optional: the control rate it runs at (30)
    obs_mode = "state"                         # optional: state, rgb or state+rgb (state)

The factory is called in the sandbox as ``factory(task=..., num_envs=...,
seed=..., weights=[Path, ...], observation_space=..., control_hz=...,
obs_mode=...)`` (keyword arguments; accept ``**kwargs`` for ones added
later) once per task, and returns an :class:`ltbench.core.policy.Policy`.

:func:`validate` refuses a folder, with every problem named, when: the
manifest is missing, is not TOML, lacks a field, has an unknown field or a
field of the wrong type or value; a weights file is not ``.safetensors`` or
does not parse as one; any file is a pickle (by name: ``.pkl``, ``.pt``,
``.pth``, ``.ckpt``, ``.npy``, ... or by content: pickle opcodes or a zip
holding a ``.pkl``, as ``torch.save`` writes); a path or symlink leaves the
folder; a file is over the size limits; a file is not a regular file.
"""

from __future__ import annotations

import difflib
import hashlib
import math
import os
import re
import shutil
import stat
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import Any

from ltbench.core.errors import ConfigError

MANIFEST = "submission.toml"
REQUIRED_FIELDS: dict[str, type | tuple[type, ...]] = {
    "name": str, "authors": list, "contact": str, "license": str, "entry_point": str,
    "weights": list, "context_length": int, "compute": str,
}
OPTIONAL_FIELDS: dict[str, type | tuple[type, ...]] = {
    "control_hz": (int, float), "obs_mode": str,
}
OBS_MODES = ("state", "rgb", "state+rgb")
"""What a submission may observe: never ``privileged`` (the hidden state and stage)."""
PICKLE_SUFFIXES = (".pkl", ".pickle", ".pt", ".pth", ".ckpt", ".joblib", ".npy", ".npz")
"""Names refused outright: formats that are, or may hold, pickles."""
ENTRY_POINT = re.compile(r"^[A-Za-z_]\w*(\.[A-Za-z_]\w*)*:[A-Za-z_]\w*$")
NAME_MAX = 100


class SubmissionError(ConfigError):
    """A submission refused before evaluation; the message names every problem."""

    def __init__(self, folder: Path, problems: list[str]) -> None:
        super().__init__(f"submission {folder} refused: " + "; ".join(problems))
        self.problems = problems


@dataclass(frozen=True)
class SizeLimits:
    file_mib: float = 256
    """Largest single file."""
    total_mib: float = 1024
    """All files together."""
    files: int = 2000
    """Most files and folders."""


@dataclass(frozen=True)
class Submission:
    """A validated submission folder."""

    folder: Path
    name: str
    authors: tuple[str, ...]
    contact: str
    license: str
    entry_point: str
    weights: tuple[str, ...]
    """Paths relative to ``folder``."""
    context_length: int
    compute: str
    control_hz: float
    obs_mode: str
    files: tuple[str, ...]
    """Every file, relative to ``folder`` (POSIX separators), sorted."""
    sha256: str
    """Of every file's relative path and contents, in order."""
    weight_parameters: int
    """Elements in all the weights files' tensors."""


def validate(folder: str | os.PathLike[str], limits: SizeLimits | None = None) -> Submission:
    """Check a submission folder; raise :class:`SubmissionError` naming every problem."""
    root = Path(folder).resolve()
    limits = limits or SizeLimits()
    if not root.is_dir():
        raise SubmissionError(root, [f"{folder} is not a folder"])
    problems: list[str] = []
    files = _walk(root, limits, problems)
    manifest = _read_manifest(root, problems)
    fields = _check_fields(manifest, problems) if manifest is not None else {}
    for rel in files:
        _check_not_pickle(root / rel, rel, problems)
    weights = _check_weights(root, fields.get("weights", []), problems)
    if "entry_point" in fields:
        _check_entry_module(root, fields["entry_point"], problems)
    if problems:
        raise SubmissionError(root, problems)
    digest = hashlib.sha256()
    for rel in files:
        digest.update(rel.encode() + b"\0" + (root / rel).read_bytes() + b"\0")
    return Submission(
        folder=root, name=fields["name"], authors=tuple(fields["authors"]),
        contact=fields["contact"], license=fields["license"],
        entry_point=fields["entry_point"], weights=tuple(fields["weights"]),
        context_length=fields["context_length"], compute=fields["compute"],
        control_hz=float(fields.get("control_hz", 30)),
        obs_mode=fields.get("obs_mode", "state"), files=tuple(files),
        sha256=digest.hexdigest(), weight_parameters=weights,
    )


def stage(submission: Submission, dest: str | os.PathLike[str]) -> Submission:
    """Copy the validated files into the empty folder ``dest`` (world-readable,
    symlinks replaced by what they point to) and validate the copy: what the
    sandbox runs is what was checked, even if the original changes meanwhile."""
    target = Path(dest)
    target.mkdir(parents=True, exist_ok=True)
    if any(target.iterdir()):
        raise ConfigError(f"staging folder {target} is not empty")
    for rel in submission.files:
        out = target / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(submission.folder / rel, out)
    staged = validate(target)
    if staged.sha256 != submission.sha256:
        raise SubmissionError(submission.folder, ["the folder changed while it was staged"])
    return staged


# ------------------------------------------------------------------- files
def _walk(root: Path, limits: SizeLimits, problems: list[str]) -> list[str]:
    """Every regular file (symlinks that stay inside followed), with the limits checked."""
    files: list[str] = []
    total, count = 0, 0
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        for name in sorted(dirnames + filenames):
            path = Path(dirpath) / name
            rel = path.relative_to(root).as_posix()
            count += 1
            if path.is_symlink():
                target = path.resolve()
                if not target.is_relative_to(root):
                    problems.append(f"symlink {rel!r} points to {os.readlink(path)!r}, "
                                    "outside the submission folder")
                    continue
                if target.is_dir():
                    problems.append(f"symlink {rel!r} points to a folder; link files only")
                    continue
            mode = path.stat().st_mode if path.exists() else 0
            if name in dirnames and not path.is_symlink():
                continue
            if not stat.S_ISREG(mode):
                problems.append(f"{rel!r} is not a regular file")
                continue
            size = path.stat().st_size
            if size > limits.file_mib * 2**20:
                problems.append(f"file {rel!r} is {size / 2**20:.1f} MiB, over the "
                                f"{limits.file_mib:g} MiB limit per file")
            total += size
            files.append(rel)
    if total > limits.total_mib * 2**20:
        problems.append(f"the files total {total / 2**20:.1f} MiB, over the "
                        f"{limits.total_mib:g} MiB limit")
    if count > limits.files:
        problems.append(f"{count} files and folders, over the limit of {limits.files}")
    return sorted(files)


def _check_not_pickle(path: Path, rel: str, problems: list[str]) -> None:
    if path.suffix.lower() in PICKLE_SUFFIXES:
        problems.append(f"{rel!r}: {path.suffix} files may hold pickles, which are refused; "
                        "save weights with safetensors")
        return
    with path.open("rb") as f:
        head = f.read(2)
    if len(head) == 2 and head[0] == 0x80 and 2 <= head[1] <= 5:
        problems.append(f"{rel!r} is a pickle (by its content); pickles are refused")
    elif zipfile.is_zipfile(path):
        with zipfile.ZipFile(path) as z:
            if any(n.endswith((".pkl", ".pickle")) for n in z.namelist()):
                problems.append(f"{rel!r} is a zip holding a pickle (torch.save format); "
                                "pickles are refused")


# ---------------------------------------------------------------- manifest
def _read_manifest(root: Path, problems: list[str]) -> dict[str, Any] | None:
    path = root / MANIFEST
    if not path.is_file():
        problems.append(f"{MANIFEST} is missing")
        return None
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        problems.append(f"{MANIFEST} is not valid TOML: {err}")
        return None


def _check_fields(manifest: dict[str, Any], problems: list[str]) -> dict[str, Any]:
    """The manifest's fields that passed their checks (the others are in ``problems``)."""
    known = {**REQUIRED_FIELDS, **OPTIONAL_FIELDS}
    for key in manifest:
        if key not in known:
            close = difflib.get_close_matches(key, known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            problems.append(f"{MANIFEST}: unknown field {key!r}{hint}")
    good: dict[str, Any] = {}
    for key, kind in known.items():
        if key not in manifest:
            if key in REQUIRED_FIELDS:
                problems.append(f"{MANIFEST}: field {key!r} is missing")
            continue
        value = manifest[key]
        if not isinstance(value, kind) or isinstance(value, bool):
            want = kind.__name__ if isinstance(kind, type) else "a number"
            problems.append(f"{MANIFEST}: field {key!r} must be {want}, got "
                            f"{type(value).__name__} {value!r}")
            continue
        problem = _field_problem(key, value)
        if problem:
            problems.append(f"{MANIFEST}: field {key!r} {problem}")
        else:
            good[key] = value
    return good


def _field_problem(key: str, value: Any) -> str:
    """What is wrong with one typed field's value ("" when nothing)."""
    if key == "name" and not 1 <= len(value.strip()) <= NAME_MAX:
        return f"must have 1 to {NAME_MAX} characters, got {len(value.strip())}"
    if key in ("contact", "license", "compute") and not value.strip():
        return "must not be empty"
    if key == "authors" and (not value or not all(isinstance(a, str) and a.strip()
                                                  for a in value)):
        return f"must be a non-empty list of names, got {value!r}"
    if key == "weights" and not all(isinstance(w, str) for w in value):
        return f"must be a list of file paths, got {value!r}"
    if key == "entry_point" and not ENTRY_POINT.match(value):
        return f"must be 'module:factory' (e.g. 'policy:make'), got {value!r}"
    if key == "context_length" and value < 1:
        return f"must be >= 1, got {value}"
    if key == "control_hz" and not 0 < value <= 1000:
        return f"must be in (0, 1000], got {value}"
    if key == "obs_mode" and value not in OBS_MODES:
        return f"must be one of {', '.join(OBS_MODES)}, got {value!r}"
    return ""


def _inside(root: Path, rel: str, what: str, problems: list[str]) -> Path | None:
    """``root / rel`` when ``rel`` is a relative path that stays in the folder."""
    pure = PurePosixPath(rel)
    if pure.is_absolute() or ".." in pure.parts or not pure.parts:
        problems.append(f"{what} {rel!r} must be a relative path inside the submission folder")
        return None
    path = (root / pure).resolve()
    if not path.is_relative_to(root):
        problems.append(f"{what} {rel!r} leaves the submission folder")
        return None
    return path


def weight_elements(path: Path) -> int:
    """The elements of every tensor in a safetensors file (its parameter count)."""
    from safetensors import safe_open

    with safe_open(str(path), "np") as f:
        return sum(math.prod(f.get_slice(key).get_shape()) for key in f.keys())


def _check_weights(root: Path, weights: list[str], problems: list[str]) -> int:
    """The weights' parameter count (elements of every tensor)."""
    count = 0
    for i, rel in enumerate(weights):
        what = f"weights[{i}]"
        path = _inside(root, rel, what, problems)
        if path is None:
            continue
        if not rel.endswith(".safetensors"):
            problems.append(f"{what} {rel!r} must be a .safetensors file (pickle-based formats "
                            "such as .pt are refused)")
            continue
        if not path.is_file():
            problems.append(f"{what} {rel!r} does not exist")
            continue
        try:
            count += weight_elements(path)
        except Exception as err:  # safetensors raises its own error types
            problems.append(f"{what} {rel!r} is not a valid safetensors file: {err}")
    return count


def _check_entry_module(root: Path, entry_point: str, problems: list[str]) -> None:
    module = entry_point.partition(":")[0].split(".")
    base = root.joinpath(*module)
    if not (base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()):
        problems.append(f"entry_point module {'.'.join(module)!r} is not a file in the "
                        f"submission folder (looked for {'/'.join(module)}.py)")

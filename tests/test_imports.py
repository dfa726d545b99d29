"""The package's import graph: no circles, a core that loads its plugins only
through the registry, and a command line whose help needs no torch."""

from __future__ import annotations

import ast
import importlib.metadata
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PLUGINS = {"ltbench.envs": "envs", "ltbench.baselines": "baselines",
           "ltbench.robottt": "robottt", "ltbench.leaderboard": "leaderboard"}
"""The plugin packages and their folders: tasks, baseline policies, RoboTTT and
the leaderboard, which install under ltbench (pyproject's package-dir) and
which the core finds through entry points (:mod:`ltbench.core.registry`)."""


def _modules() -> dict[str, Path]:
    """Every module of the distribution by its import name: the core from
    ``ltbench/``, each plugin from its own top-level folder."""
    out = {}
    for package, folder in {"ltbench": "ltbench", **PLUGINS}.items():
        for path in sorted((ROOT / folder).rglob("*.py")):
            parts = path.relative_to(ROOT / folder).with_suffix("").parts
            parts = parts[:-1] if parts[-1] == "__init__" else parts
            out[".".join((package, *parts))] = path
    return out


def _plugin(module: str) -> str | None:
    return next((p for p in PLUGINS if module == p or module.startswith(p + ".")), None)


def _type_checking_only(tree: ast.Module) -> set[int]:
    """Line numbers of the imports under ``if TYPE_CHECKING:`` (never run)."""
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for inner in node.body:
                for sub in ast.walk(inner):
                    lines.add(getattr(sub, "lineno", -1))
    return lines


def _imports(path: Path) -> Iterator[str]:
    """Every module an import statement names, at any depth of the file."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_only(tree)
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module
            yield from (f"{node.module}.{a.name}" for a in node.names)


def import_graph() -> dict[str, set[str]]:
    """module -> the project's modules it imports (a name resolves to its
    longest known module: ``from ltbench.data.collect import X`` is ``ltbench.data.collect``)."""
    modules = _modules()
    graph: dict[str, set[str]] = {name: set() for name in modules}
    for name, path in modules.items():
        for target in _imports(path):
            while target and target not in modules:
                target = target.rpartition(".")[0]
            if target and target != name and not name.startswith(target + "."):
                graph[name].add(target)
    return graph


def circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    sys.setrecursionlimit(max(sys.getrecursionlimit(), 10_000))
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def test_the_walk_finds_a_planted_circle_and_a_planted_plugin_import() -> None:
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}
    assert circles(graph) == [["a", "b", "c"]]
    real = import_graph()
    assert "ltbench.core.registry" in real["ltbench"], "the walk must see the package's imports"
    assert any("ltbench.learning.learned" in deps for name, deps in real.items()
               if name.startswith("ltbench.baselines")), "plugins import the core"


def test_no_module_imports_itself_back_in_a_circle() -> None:
    assert circles(import_graph()) == []


def test_the_core_imports_no_plugin() -> None:
    bad = sorted((name, dep) for name, deps in import_graph().items() if _plugin(name) is None
                 for dep in deps if _plugin(dep) is not None)
    assert bad == [], "the core reaches a plugin only through the registry: " + repr(bad)


LAYERS = ("core", "data", "learning", "evaluation", "reporting", "experiments", "bench", "cli")
"""The core's subpackages from the bottom up: a module imports only from its
own layer and the ones below it."""


def _layer(module: str) -> int | None:
    parts = module.split(".")
    if parts[0] != "ltbench" or len(parts) < 2 or parts[1] not in LAYERS:
        return None
    return LAYERS.index(parts[1])


def test_the_core_layers_import_downwards_only() -> None:
    upward = {(a, b) for a, deps in import_graph().items() for b in deps
              if _layer(a) is not None and _layer(b) is not None
              and _layer(b) > _layer(a)}  # type: ignore[operator]
    assert upward == set(), "an import against the layers"


def test_only_the_command_line_parses_arguments() -> None:
    """argparse is ``ltbench/cli``'s: a library module takes typed arguments
    and a subcommand's parser lives in the command line's package."""
    parsing = sorted(name for name, path in _modules().items()
                     if _layer(name) is not None and not name.startswith("ltbench.cli")
                     and "argparse" in set(_imports(path)))
    assert parsing == []


@pytest.mark.parametrize("argv", [["--help"], ["list"]])
def test_the_command_line_answers_help_and_list_without_torch(argv: list[str]) -> None:
    code = ("import sys\nfrom ltbench.cli.main import main\n"
            f"try:\n    main({argv!r})\nexcept SystemExit:\n    pass\n"
            "print('TORCH' if 'torch' in sys.modules else 'NO TORCH')")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, timeout=120, cwd=ROOT).stdout
    assert out.strip().splitlines()[-1] == "NO TORCH"


def test_the_distribution_installs_ltbench_alone(tmp_path: Path) -> None:
    """The wheel's file list: ``ltbench`` is its one top-level package, with
    every package folder of the repository under it (none forgotten)."""
    import zipfile

    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "-q", "-w", str(tmp_path), str(ROOT)], check=True, capture_output=True,
                   timeout=300)
    (wheel,) = tmp_path.glob("ltbench-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    tops = {n.split("/")[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"ltbench"}
    installed = {str(Path(n).parent).replace("/", ".") for n in names if n.endswith("__init__.py")}
    assert installed == set(_packages()), "a package folder is missing from pyproject's list"
    top_level = importlib.metadata.distribution("ltbench").read_text("top_level.txt") or ""
    assert top_level.split() == ["ltbench"]  # the editable install this suite runs on


def _packages() -> list[str]:
    return sorted({name for name, path in _modules().items() if path.name == "__init__.py"})

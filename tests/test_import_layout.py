"""The package's import graph: no circle anywhere, imports inside functions counted too (a lazy
import that closes a circle still couples the modules both ways), and in particular none between
the runner, the profile, the rig and the backends, as the design card asks. Read from the source with `ast`, so a lazy import that closes a circle is
found before it ever bites; a fresh interpreter then imports every module first, alone."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

from helpers import ROOT

PACKAGE = ROOT / "flexflip_cli"


def module_names() -> dict[str, Path]:
    names = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        names[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return names


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def imported(path: Path, known: set[str], *, module_level_only: bool) -> set[str]:
    """The package modules `path` imports (`from a import b` counts `a.b` when that is a module);
    imports under `if TYPE_CHECKING:` never run and do not count."""
    found: set[str] = set()

    def visit(node: ast.AST) -> None:
        if isinstance(node, ast.If) and _is_type_checking(node):
            return
        if module_level_only and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            return  # runs when called, not when the module is imported
        if isinstance(node, ast.Import):
            found.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module)
            found.update(f"{node.module}.{a.name}" for a in node.names)
        for child in ast.iter_child_nodes(node):
            visit(child)

    visit(ast.parse(path.read_text()))
    return {m for m in found if m in known}


def graph(*, module_level_only: bool) -> dict[str, set[str]]:
    mods = module_names()
    return {name: imported(path, set(mods), module_level_only=module_level_only) - {name} for name, path in mods.items()}


def circles(g: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(g[v]):
            if w not in index:
                connect(w)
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

    for v in sorted(g):
        if v not in index:
            connect(v)
    return found


def test_the_circle_finder_finds_a_planted_circle_and_no_false_one():
    assert circles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert circles({"a": {"b"}, "b": {"c"}, "c": set(), "d": {"a", "c"}}) == []


def test_no_module_level_import_circle_in_the_package():
    assert circles(graph(module_level_only=True)) == []


def test_no_import_circle_in_the_package_even_through_imports_inside_functions():
    g = graph(module_level_only=False)
    assert circles(g) == []
    # the graph is the real one: the CLI reaches the command modules and the analysis its journal
    assert "flexflip_cli.cli_shared" in g["flexflip_cli.cli"]
    assert "flexflip_cli.analysis.journal" in g["flexflip_cli.analysis.load"]


CORE = ("flexflip_cli.runner", "flexflip_cli.profile", "flexflip_cli.rig", "flexflip_cli.sweeps",
        "flexflip_cli.stop_control", "flexflip_cli.backends.")


def test_no_import_circle_at_all_between_the_runner_the_profile_the_rig_and_the_backends():
    g = graph(module_level_only=False)
    core = {m for m in g if m.startswith(CORE)}
    assert circles({m: g[m] & core for m in core}) == []
    assert "flexflip_cli.profile" in core and "flexflip_cli.backends.real" in core


@pytest.mark.slow
def test_every_module_imports_first_in_a_fresh_interpreter():
    """Each module imported before any other of the package (a circle shows up as an
    ImportError of a partly initialised module); one interpreter, the package forgotten between."""
    code = (
        "import importlib, sys\n"
        f"names = {sorted(m for m in module_names() if not m.endswith('__main__'))!r}\n"
        "bad = []\n"
        "for name in names:\n"
        "    for loaded in [m for m in sys.modules if m == 'flexflip_cli' or m.startswith('flexflip_cli.')]:\n"
        "        del sys.modules[loaded]\n"
        "    try:\n"
        "        importlib.import_module(name)\n"
        "    except ImportError as exc:\n"
        "        if 'partially initialized' in str(exc) or 'circular' in str(exc):\n"
        "            bad.append(f'{name}: {exc}')\n"
        "print('\\n'.join(bad))\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                       env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"})
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == ""

"""The runtime never imports the training side: ``service/`` names no ``model_export`` module,
the training commands reach ``gmflow`` through entry points, a runtime-only install says what to
install, and ``model_export`` itself has no import cycle."""

from __future__ import annotations

import argparse
import ast
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import pytest

from service import cli, commands
from tests.support import REPO_ROOT

TRAINING_COMMANDS = {"train", "export", "eval", "synth", "bop"}
IMPORTING_CALLS = {"import_module", "__import__", "find_spec", "import_string"}


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return action.choices


def imported_modules(tree: ast.AST) -> list[tuple[int, str]]:
    """(line, module) of every import statement, and of every string passed to an importing call."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            found.append((node.lineno, node.module))
        elif isinstance(node, ast.Call):
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")
            if name in IMPORTING_CALLS:
                found += [(node.lineno, arg.value) for arg in node.args
                          if isinstance(arg, ast.Constant) and isinstance(arg.value, str)]
    return found


def test_no_runtime_module_imports_the_training_side():
    offenders = []
    for path in sorted((REPO_ROOT / "service").rglob("*.py")):
        for line, module in imported_modules(ast.parse(path.read_text(), str(path))):
            if module.split(".")[0] == "model_export":
                offenders.append(f"{path.relative_to(REPO_ROOT)}:{line} {module}")
    assert not offenders, offenders


def test_the_ast_check_sees_lazy_and_string_imports():
    tree = ast.parse("def f():\n    import model_export.train\n    importlib.import_module('model_export.bop')\n")
    assert [m for _, m in imported_modules(tree)] == ["model_export.train", "model_export.bop"]


def module_imports(root: Path, package: str) -> dict[str, set[str]]:
    """The package's import graph: module -> the package's modules it imports anywhere (lazy
    imports included, ``if TYPE_CHECKING:`` blocks excluded), resolved to module files."""
    files = {".".join(p.relative_to(root).with_suffix("").parts).removesuffix(".__init__"): p
             for p in (root / package).rglob("*.py")}

    def resolve(name: str) -> str | None:
        while name and name not in files:
            name = name.rpartition(".")[0]
        return name or None

    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        tree = ast.parse(path.read_text(), str(path))
        for node in ast.walk(tree):
            if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", "")) == "TYPE_CHECKING":
                node.body = []
        targets = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    parent = module if path.name == "__init__.py" else module.rpartition(".")[0]
                    for _ in range(node.level - 1):
                        parent = parent.rpartition(".")[0]
                    base = f"{parent}.{base}".rstrip(".")
                targets |= {f"{base}.{alias.name}" for alias in node.names}  # a submodule, or a name in base
        graph[module] = {t for t in map(resolve, targets) if t and t != module and t.split(".")[0] == package}
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str]:
    """One import cycle of ``graph`` (its modules in order, the first repeated at the end), or []."""
    state: dict[str, str] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str]:
        state[node] = "open"
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == "open":
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        state[node] = "done"
        stack.pop()
        return []

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return []


def test_the_training_package_has_no_import_cycle():
    graph = module_imports(REPO_ROOT, "model_export")
    assert "model_export.evaluation.shards" in graph["model_export.classical"]  # the graph sees the imports
    assert find_cycle(graph) == []


def test_the_cycle_finder_finds_a_lazy_cycle(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "a.py").write_text("from pkg.b import x\n")
    (package / "b.py").write_text("def x():\n    from . import a\n")
    (package / "c.py").write_text("from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from pkg import a\n")
    assert find_cycle(module_imports(tmp_path, "pkg")) == ["pkg.a", "pkg.b", "pkg.a"]


def test_help_lists_the_runtime_and_the_training_commands():
    names = set(subcommands(cli.build_parser()))
    assert {"serve", "refine", "demo", "loadtest", "bench"} <= names
    assert TRAINING_COMMANDS <= names, "entry points come from the installed metadata: pip install -e '.[train,dev]'"
    bench = subcommands(cli.build_parser())["bench"]
    assert {"service", "pipeline"} <= set(subcommands(bench))


def test_a_training_command_forwards_its_flags_to_its_module(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["eval", "--help"])
    assert exit_.value.code == 0
    assert "--pose-readout" in capsys.readouterr().out  # the evaluation's own parser answered


def test_a_command_whose_package_is_missing_says_what_to_install(monkeypatch, capsys):
    missing = EntryPoint(name="train", value="no_such_training_package.commands:train", group=commands.COMMANDS_GROUP)
    monkeypatch.setattr(commands, "entry_points", lambda group: [missing] if group == commands.COMMANDS_GROUP else [])
    assert "train" in subcommands(cli.build_parser())
    assert cli.main(["train", "--help"]) == 2
    assert "pip install -e '.[train]'" in capsys.readouterr().err


CHILD_WITHOUT_TORCH = r'''
import sys

sys.modules["torch"] = None  # as if not installed: `import torch` raises ImportError, find_spec finds nothing
from service.cli import main

sys.exit(main(sys.argv[1:]))
'''


@pytest.mark.parametrize("argv", [["train", "--help"], ["bench", "pipeline"]])
def test_without_torch_the_training_commands_name_the_extra(argv):
    """A runtime-only install: the commands are listed, and running one says which extra to install."""
    proc = subprocess.run([sys.executable, "-c", CHILD_WITHOUT_TORCH, *argv], cwd=REPO_ROOT, capture_output=True,
                          text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr[-2000:]
    assert "pip install -e '.[train]'" in proc.stderr

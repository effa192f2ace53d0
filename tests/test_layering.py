"""Imports go down the package's layers only: a module may import its own package or a lower layer.

ground (configs, vocabulary, model_inputs, files, errors, cli, host_memory, compilation_cache, native)
  < model, data (neither imports the other)
  < evaluation < training < convert < agent;  launch/ scripts sit above all of them.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

PACKAGE = pathlib.Path(__file__).resolve().parents[1] / "emma_jax"
GROUND = ("configs", "vocabulary", "model_inputs", "files", "errors", "cli", "host_memory", "compilation_cache", "native")
LAYERS = {**{name: 0 for name in GROUND}, "model": 1, "data": 1, "evaluation": 2, "training": 3, "convert": 4, "agent": 5}


def imported_parts(tree: ast.Module) -> list[tuple[int, str]]:
    """(line, top-level part of emma_jax) of every emma_jax import in a module, nested ones included."""
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.module.split(".")[0] == "emma_jax":
            path = node.module.split(".")
            found += [(node.lineno, path[1])] if len(path) > 1 else [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, a.name.split(".")[1]) for a in node.names if a.name.startswith("emma_jax.")]
    return found


def upward_imports(package: pathlib.Path) -> list[str]:
    """Every import of a higher layer, or of the other package of the same layer, as 'file:line a -> b'."""
    problems = []
    for path in sorted(package.rglob("*.py")):
        part = path.relative_to(package).with_suffix("").parts[0]
        if part == "__init__":
            continue
        if part not in LAYERS:
            problems.append(f"{path.name}: {part} has no layer; add it to LAYERS")
            continue
        for line, target in imported_parts(ast.parse(path.read_text(), str(path))):
            if target == part or target not in LAYERS:
                continue
            if LAYERS[target] > LAYERS[part] or (LAYERS[target] == LAYERS[part] and LAYERS[part] > 0):
                problems.append(f"{path.relative_to(package.parent)}:{line} {part} -> {target}")
    return problems


def test_imports_go_down_the_layers():
    assert upward_imports(PACKAGE) == []


@pytest.mark.parametrize(
    "module, source, expected",
    [
        ("model/x.py", "from emma_jax.data.batch import BatchShape\n", ["model -> data"]),
        ("data/x.py", "def f():\n    from emma_jax.training import loop\n", ["data -> training"]),
        ("training/x.py", "import emma_jax.convert.original\n", ["training -> convert"]),
        ("configs.py", "from emma_jax import model\n", ["configs -> model"]),
        ("evaluation/x.py", "from emma_jax import vocabulary\nfrom emma_jax.data import batch\nfrom emma_jax.evaluation import metrics\n", []),
    ],
)
def test_the_check_finds_upward_imports(tmp_path, module, source, expected):
    package = tmp_path / "emma_jax"
    (package / module).parent.mkdir(parents=True, exist_ok=True)
    (package / module).write_text(source)
    assert [p.split(" ", 1)[1] for p in upward_imports(package)] == expected

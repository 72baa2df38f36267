"""The models layer stays readable: no function over 80 lines, no module over 700.

Lines are counted from a function's ``def`` (its decorators included) to its last
line, docstring and comments included: what a reader has to hold at once. A nested
function counts within its parent and on its own.
"""

from __future__ import annotations

import ast
from pathlib import Path

MODELS = Path(__file__).resolve().parent.parent / "models"
MAX_FUNCTION_LINES = 80
MAX_MODULE_LINES = 700


def function_lengths(path: Path) -> list[tuple[str, int, int]]:
    """(qualified name, first line, lines) of every function and method in a module."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found: list[tuple[str, int, int]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                first = min([child.lineno] + [d.lineno for d in child.decorator_list])
                found.append((prefix + child.name, first, child.end_lineno - first + 1))
                visit(child, prefix + child.name + ".")
            elif isinstance(child, ast.ClassDef):
                visit(child, prefix + child.name + ".")
            else:
                visit(child, prefix)

    visit(tree, "")
    return found


def modules() -> list[Path]:
    return sorted(MODELS.rglob("*.py"))


def test_models_has_modules():
    names = {p.relative_to(MODELS).as_posix() for p in modules()}
    assert {"state.py", "features.py", "sim/physics.py"} <= names


def test_no_function_over_80_lines():
    long_ = [f"{p.relative_to(MODELS.parent)}:{line} {name} ({n} lines)"
             for p in modules() for name, line, n in function_lengths(p) if n > MAX_FUNCTION_LINES]
    assert not long_, f"functions over {MAX_FUNCTION_LINES} lines:\n" + "\n".join(long_)


def test_no_module_over_700_lines():
    long_ = [f"{p.relative_to(MODELS.parent)} ({n} lines)" for p in modules()
             if (n := len(p.read_text().splitlines())) > MAX_MODULE_LINES]
    assert not long_, f"modules over {MAX_MODULE_LINES} lines:\n" + "\n".join(long_)


def test_the_counter_sees_a_long_function(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("class A:\n    @staticmethod\n    def f():\n" + "        x = 1\n" * 85 + "\ndef g():\n    pass\n")
    got = {name: n for name, _, n in function_lengths(src)}
    assert got == {"A.f": 87, "g": 2}

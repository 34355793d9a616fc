"""The package's shape: wings by role, small modules and functions, short module docstrings,
no references to the tracker in code. Read from the source with ``ast``; nothing is imported."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "caelo_graph"
SOURCES = sorted(PACKAGE.rglob("*.py"))
MAX_TOP_MODULES = 8  # besides __init__.py: the ground floor (cli, config, errors, se3, types, ...)
MAX_MODULE_LINES = 600
MAX_FUNCTION_LINES = 80
MAX_MODULE_DOC_LINES = 30
TRACKER = re.compile(r"\bissues? ?#?\d+", re.IGNORECASE)


def _name(p: Path) -> str:
    return str(p.relative_to(PACKAGE.parent))


def test_few_modules_sit_at_the_top() -> None:
    top = sorted(p.name for p in PACKAGE.glob("*.py") if p.name != "__init__.py")
    assert len(top) <= MAX_TOP_MODULES, top


@pytest.mark.parametrize("path", SOURCES, ids=_name)
def test_module_size_functions_and_docstring(path: Path) -> None:
    src = path.read_text(encoding="utf-8")
    assert src.count("\n") <= MAX_MODULE_LINES, f"{_name(path)}: {src.count(chr(10))} lines"
    tree = ast.parse(src)
    doc = ast.get_docstring(tree, clean=False) or ""
    assert doc.count("\n") + 1 <= MAX_MODULE_DOC_LINES or not doc, f"{_name(path)}: docstring too long"
    long = [(n.name, n.end_lineno - n.lineno + 1) for n in ast.walk(tree)
            if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.end_lineno - n.lineno + 1 > MAX_FUNCTION_LINES]
    assert not long, f"{_name(path)}: functions over {MAX_FUNCTION_LINES} lines: {long}"
    refs = [i for i, line in enumerate(src.splitlines(), 1) if TRACKER.search(line)]
    assert not refs, f"{_name(path)}: tracker references on lines {refs}"


def test_the_checks_see_a_long_function() -> None:
    """The AST measure itself: a 90-line function is over the bound."""
    body = "\n".join(f"    x{i} = {i}" for i in range(89))
    node = ast.parse(f"def f():\n{body}\n").body[0]
    assert node.end_lineno - node.lineno + 1 == 90 > MAX_FUNCTION_LINES

"""Imports of lapp's own modules sit at the top of a module; the few inside functions say why on their line.
Lazy imports stay for heavy third-party libraries (torch, the simulators, litellm, ...), not for our own code,
where they mostly hid import cycles that the layers contract (pyproject.toml) now forbids."""

from __future__ import annotations

import ast

import pytest

from tests.conftest import ROOT

OWN = ("lapp_cli", "lapp_backends")
MOST = 12  # the count today: lower it when one goes, never raise it

pytestmark = pytest.mark.unit  # the source, read as text


def lazy_own_imports() -> list[tuple[str, str]]:
    """(``file:line``, source line) of every import of a lapp module inside a function."""
    found = []
    for path in sorted([*(ROOT / "src" / "lapp_cli").rglob("*.py"), *(ROOT / "backends").rglob("*.py")]):
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        for fn in ast.walk(ast.parse(text)):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                names = ([node.module or ""] if isinstance(node, ast.ImportFrom) and node.level == 0
                         else [a.name for a in node.names] if isinstance(node, ast.Import) else [])
                if not any(name.split(".")[0] in OWN for name in names):
                    continue
                where = f"{path.relative_to(ROOT)}:{node.lineno}"
                if where not in dict(found):  # once, though a nested function's imports are walked twice
                    found.append((where, lines[node.end_lineno - 1]))
    return found


def test_few_lapp_modules_are_imported_inside_functions_and_each_says_why() -> None:
    found = lazy_own_imports()
    assert len(found) <= MOST, "\n".join(where for where, _ in found)
    assert [where for where, line in found if "# why" not in line] == []

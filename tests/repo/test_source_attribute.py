"""The task file a spec was loaded from is a field (``spec.source_file``), never a private attribute."""

from __future__ import annotations

import ast

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.unit


def test_no_module_reads_a_private_source_attribute() -> None:
    """The path used to ride as ``spec._source``, set after loading and read with getattr."""
    found = []
    for path in [*(ROOT / "src").rglob("*.py"), *(ROOT / "backends").rglob("*.py")]:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Attribute) and node.attr == "_source":
                found.append(f"{path}:{node.lineno}")
            if isinstance(node, ast.Constant) and node.value == "_source":
                found.append(f"{path}:{node.lineno}")
    assert found == []

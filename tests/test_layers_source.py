"""The task file a spec was loaded from is a field of the spec, set by the loader alone."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

from lapp_cli.spec import SpecError, resolved_dict
from lapp_cli.spec.loader import dumps_toml
from lapp_cli.spec.models import schema_rows
from lapp_cli.validate import load_task

from .conftest import TASKS

ROOT = Path(__file__).resolve().parent.parent


def test_a_loaded_spec_names_its_file_and_no_dump_carries_it(tmp_path: Path) -> None:
    task = tmp_path / "mine.toml"
    task.write_text('[task]\nname = "mine"\nextends = "plane.toml"\n')
    (tmp_path / "plane.toml").write_text((TASKS / "plane.toml").read_text())
    spec = load_task(task)
    assert spec.source_file == task.resolve()
    assert "source_file" not in resolved_dict(spec)
    assert "source_file" not in dumps_toml(spec)
    assert "source_file" not in spec.model_dump()
    assert not any(row[0].startswith("source_file") for row in schema_rows())


def test_a_task_file_cannot_set_the_source_file(tmp_path: Path) -> None:
    task = tmp_path / "mine.toml"
    task.write_text('source_file = "/etc/passwd"\n[task]\nname = "mine"\nextends = "plane.toml"\n')
    (tmp_path / "plane.toml").write_text((TASKS / "plane.toml").read_text())
    with pytest.raises(SpecError) as err:
        load_task(task)
    assert f"{task}: source_file: unknown key" in str(err.value)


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

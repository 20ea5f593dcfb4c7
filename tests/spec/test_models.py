"""The spec models: Python lists still validate, and every field has a description."""

from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import BaseModel

from lapp_cli.spec import SpecError, TaskSpec, models, resolved_dict
from lapp_cli.spec.loader import dumps_toml
from lapp_cli.spec.models import schema_rows
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytestmark = pytest.mark.unit


def test_python_lists_still_validate() -> None:  # presets and tests build specs from lists
    spec = load_task(TASKS / "bounding.toml")
    assert TaskSpec.model_validate(spec.model_dump()) == spec
    teacher = models.TeacherSpec(criteria=[models.CriterionSpec(metric="upright", weight=1.0),
                                           models.CriterionSpec(metric="foot_slip", weight=0.0)])
    assert [c.name for c in teacher.criteria] == ["upright"]  # weight 0 drops it here too
    with pytest.raises(ValueError, match="more than one entry named 'command'"):
        models.StateSpec(predictor=["command", "command"])


# --- descriptions and the schema ------------------------------------------------------------------------


def all_models(model: type[BaseModel] = TaskSpec, seen: set[type] | None = None) -> set[type[BaseModel]]:
    seen = set() if seen is None else seen
    seen.add(model)
    for info in model.model_fields.values():
        for inner in models._models_in(info.annotation):
            if inner not in seen:
                all_models(inner, seen)
    return seen


def test_every_field_has_a_description() -> None:
    found = all_models()
    assert {models.CriterionSpec, models.ObsTerm, models.LlmVar, models.SuccessCondition} <= found
    missing = [f"{m.__name__}.{name}" for m in found for name, info in m.model_fields.items()
               if not (info.description or "").strip()]
    assert missing == []
    assert all(text.strip() for text in models.TABLE_KEYS.values())
    rows = models.schema_rows()
    assert all(row[3] for row in rows) and len({row[0] for row in rows}) == len(rows)
    keys = {row[0] for row in rows}
    assert {"teacher.criteria.NAME.weight", "teacher.criteria.NAME.order", "state.predictor.NAME.enabled",
            "observation.policy.NAME.scale", "eval.success.conditions.NAME.min", "reward.NAME.weight"} <= keys


# --- the task file a spec was loaded from: a field the loader alone sets -----------------------------------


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

"""What the warp backend refuses or needs installed: one spec error naming the key."""

from __future__ import annotations

import importlib.util

import pytest
import torch

from lapp_cli.spec import SpecError
from lapp_cli.validate import load_task
from tests.conftest import TASKS

pytest.importorskip("mujoco_warp", reason="the warp extra is not installed (pip install 'lapp-cli[warp]')")
torch.set_num_threads(1)

pytestmark = pytest.mark.unit


def test_what_warp_cannot_simulate_yet_is_one_spec_error_naming_the_key() -> None:
    with pytest.raises(SpecError) as err:
        load_task(TASKS / "plane.toml", ["sim.backend='warp'", "sim.robot='menagerie:unitree_go2'"])
    # (without the menagerie package installed, that is a second problem of the same key)
    assert {p.key for p in err.value.problems} == {"sim.robot"}
    assert any("not supported on warp" in p.message and "run on mujoco" in p.message for p in err.value.problems)


def test_without_the_warp_extra_the_backend_names_the_install(monkeypatch: pytest.MonkeyPatch) -> None:
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "mujoco_warp" else real(name, *a))
    with pytest.raises(SpecError) as err:
        load_task(TASKS / "plane.toml", ["sim.backend='warp'"])
    assert "lapp-cli[warp]" in str(err.value)

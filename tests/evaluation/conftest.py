"""The shipped tasks the evaluation tests read: loaded once per module."""

from __future__ import annotations

import pytest

from lapp_cli.validate import load_task
from tests.conftest import TASKS


@pytest.fixture(scope="module")
def plane():
    return load_task(TASKS / "plane.toml")


@pytest.fixture(scope="module")
def backflip():
    return load_task(TASKS / "backflip.toml")

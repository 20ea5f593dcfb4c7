"""The training loop's own choices, on a real Trainer (the runs themselves: tests/e2e/test_train.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from tests.conftest import make_trainer

pytestmark = pytest.mark.integration


def test_a_process_pinned_to_one_core_updates_on_one_torch_thread(tmp_path: Path) -> None:
    cores = os.sched_getaffinity(0)
    os.sched_setaffinity(0, {min(cores)})  # as taskset or a container's cpuset would
    try:
        trainer = make_trainer(tmp_path, "train.torch_threads=2", "preference.enabled=false")
        assert trainer.update_threads == 1 and torch.get_num_threads() == 1
    finally:
        os.sched_setaffinity(0, cores)

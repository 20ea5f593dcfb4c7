"""Pairs files: seeded mutations of a real file are read back or refused in one line, never a crash."""

from __future__ import annotations

from pathlib import Path

import pytest

from lapp_cli.pairs import PairSet
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.errors import SpecError
from tests.conftest import MUTATIONS_PER_READER, fuzz

pytestmark = pytest.mark.unit


def test_pairs_file_reader_refuses_damaged_files_in_one_line(tmp_path: Path) -> None:
    path = labelled_pairs(6, steps=8, seed=1).save(tmp_path / "pairs.npz")
    original = path.read_bytes()
    refused = fuzz(original, tmp_path / "fuzzed.npz", PairSet.load, (ValueError, SpecError), seed=11)
    assert refused > MUTATIONS_PER_READER // 3  # most mutations damage the file; each was refused cleanly

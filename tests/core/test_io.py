"""Fuzz the readers of shared files (checkpoint JSON and torch files) with seeded mutations of real files:
each mutation is read back or refused as one clear input error, never any other exception, and reading
never changes a file; a crafted pickle never runs."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.io import load_tensors, read_json
from lapp_cli.pairs import PairSet
from lapp_cli.spec.errors import SpecError
from tests.conftest import MUTATIONS_PER_READER, fuzz

pytestmark = pytest.mark.unit


def test_checkpoint_json_reader_refuses_damaged_files_in_one_line(tmp_path: Path) -> None:
    original = json.dumps({"iteration": 50, "task": "plane", "labels": [1, 2, 3, 4], "cost_usd": None}).encode()
    refused = fuzz(original, tmp_path / "meta.json", lambda p: read_json(p, "checkpoint metadata"), (SpecError,),
                   seed=12)
    assert refused > 0


def test_torch_file_reader_refuses_damaged_files_in_one_line(tmp_path: Path) -> None:
    buf = io.BytesIO()
    torch.save({"torch_rng": torch.get_rng_state(), "totals": {"labels": [1, 2, 3, 4], "cost_usd": 0.5},
                "weights": torch.randn(8, 8)}, buf)
    refused = fuzz(buf.getvalue(), tmp_path / "trainer.pt", lambda p: load_tensors(p, "trainer state"),
                   (SpecError,), seed=13)
    assert refused > MUTATIONS_PER_READER // 3


@pytest.mark.parametrize("reader", ["pairs", "tensors"])
def test_crafted_pickle_never_runs(tmp_path: Path, reader: str) -> None:
    """A file that would run code when unpickled is refused and the code does not run."""
    marker = tmp_path / "pwned"

    class Exploit:
        def __reduce__(self):  # what a crafted file does: call a function on load
            return (Path.touch, (marker,))

    if reader == "pairs":
        arrays = {"meta": np.array(json.dumps({"format": "lapp-pairs", "version": 1})),
                  "pair_id": np.array([Exploit()], dtype=object)}
        with open(tmp_path / "bad.npz", "wb") as fh:
            np.savez(fh, **arrays, allow_pickle=True)
        with pytest.raises((ValueError, SpecError)):
            PairSet.load(tmp_path / "bad.npz")
    else:
        torch.save({"state": Exploit()}, tmp_path / "bad.pt")
        with pytest.raises(SpecError, match="refusing"):
            load_tensors(tmp_path / "bad.pt", "trainer state")
    assert not marker.exists()

"""Fuzz the readers of shared files (pairs files, checkpoint JSON and torch files, predictor weights) with
seeded mutations of real files: each mutation is read back or refused as one clear input error, never any
other exception, and reading never changes a file."""

from __future__ import annotations

import hashlib
import io
import json
import shutil
import time
import zipfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.io import load_tensors, read_json
from lapp_cli.pairs import PairSet
from lapp_cli.predictor import NetConfig, PreferenceReward
from lapp_cli.predictor.networks import init_params
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.errors import SpecError

SECONDS_PER_READER = 3.0
MUTATIONS_PER_READER = 150


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One random edit of the kinds a truncated copy, a bad disk or a hand edit makes."""
    b = bytearray(data)
    kind = rng.integers(7)
    if kind == 0 or not b:  # truncate
        return bytes(b[: rng.integers(0, max(1, len(b)))])
    pos = int(rng.integers(len(b)))
    span = int(rng.integers(1, 64))
    if kind == 1:  # overwrite with random bytes
        b[pos:pos + span] = rng.integers(0, 256, min(span, len(b) - pos), dtype=np.uint8).tobytes()
    elif kind == 2:  # flip one bit
        b[pos] ^= 1 << int(rng.integers(8))
    elif kind == 3:  # delete a span
        del b[pos:pos + span]
    elif kind == 4:  # duplicate a span
        b[pos:pos] = b[pos:pos + span]
    elif kind == 5:  # random garbage of the same length
        return rng.integers(0, 256, len(b), dtype=np.uint8).tobytes()
    else:  # a zip member rewritten (keeps the container valid, breaks the content)
        return _rewrite_member(data, rng) or bytes(b)
    return bytes(b)


def _rewrite_member(data: bytes, rng: np.random.Generator) -> bytes | None:
    try:
        src = zipfile.ZipFile(io.BytesIO(data))
        names = src.namelist()
    except zipfile.BadZipFile:
        return None
    victim = names[int(rng.integers(len(names)))]
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for name in names:
            content = src.read(name)
            if name == victim:
                content = content[: int(rng.integers(len(content) + 1))] + rng.bytes(int(rng.integers(0, 32)))
            dst.writestr(name, content)
    return out.getvalue()


def digest(folder: Path) -> dict[str, str]:
    return {str(p.relative_to(folder)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def fuzz(original: bytes, target: Path, read: Callable[[Path], object], accepted: tuple[type[BaseException], ...],
         seed: int) -> int:
    """Write mutations of ``original`` to ``target`` and read each; returns how many were refused."""
    rng = np.random.default_rng(seed)
    refused = 0
    neighbour = target.parent / "untouched.bin"
    neighbour.write_bytes(b"a file beside the damaged one")
    before = digest(target.parent)
    deadline = time.monotonic() + SECONDS_PER_READER
    for _ in range(MUTATIONS_PER_READER):
        if time.monotonic() > deadline:
            break
        data = mutate(original, rng)
        target.write_bytes(data)
        before[target.name] = hashlib.sha256(data).hexdigest()
        try:
            read(target)
        except accepted as exc:
            refused += 1
            assert "\n" not in str(exc), f"a refusal must be one line: {exc!r}"
            assert str(target) in str(exc) or target.name in str(exc), f"the error must name the file: {exc}"
        assert digest(target.parent) == before, "reading a file must not change any file"
    return refused


def test_pairs_file_reader_refuses_damaged_files_in_one_line(tmp_path: Path) -> None:
    path = labelled_pairs(6, steps=8, seed=1).save(tmp_path / "pairs.npz")
    original = path.read_bytes()
    refused = fuzz(original, tmp_path / "fuzzed.npz", PairSet.load, (ValueError, SpecError), seed=11)
    assert refused > MUTATIONS_PER_READER // 3  # most mutations damage the file; each was refused cleanly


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


def test_predictor_reader_refuses_damaged_weights_in_one_line(tmp_path: Path) -> None:
    cfg = NetConfig("transformer", 5, 8, 1, 16, 4, (12, 12))
    params = init_params(cfg, [torch.Generator().manual_seed(i) for i in range(2)])
    saved = PreferenceReward(cfg, params, torch.zeros(5), torch.ones(5)).save(tmp_path / "saved")
    original = (saved / "weights.pt").read_bytes()
    target = tmp_path / "fuzzed"
    target.mkdir()
    shutil.copy(saved / "predictor.json", target / "predictor.json")
    refused = fuzz(original, target / "weights.pt", lambda p: PreferenceReward.load(p.parent),
                   (ValueError, SpecError), seed=14)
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

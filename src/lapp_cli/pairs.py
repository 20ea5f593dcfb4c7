"""Segment pairs (optionally labelled): the one file format shared by `lapp label`, `lapp fit` and runs.

File format "lapp-pairs" version 1: a single ``.npz`` (numpy zip) holding

- ``seg.<variable>``: float32 (P, 2, T, *shape) — the two segments of each of P pairs, one array per
  named state variable (names from ``lapp_cli.state``), T policy steps each;
- ``pair_id``: int64 (P,) — stable ids (the labeller cache and resume key on them);
- ``iteration``: int64 (P,) — PPO iteration the pair was captured at (-1 = initial rollout);
- ``label``: float32 (P,) — y in {0, 0.5, 1} (0: first segment preferred, 1: second), NaN = unlabelled
  or dropped (reply 3 = incomparable, or a failed prompt);
- ``votes``: int32 (P, 4) — how many samples answered 0, 1, 2, 3 for the pair;
- ``meta``: a JSON string: {"format": "lapp-pairs", "version": 1, "dt": policy dt in s, "task": name, ...}.

Written atomically.  ``np.load(path)`` is enough to read it from any tool.
"""

from __future__ import annotations

import io
import json
import struct
import tokenize
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lapp_cli.io import atomic_write
from lapp_cli.spec.errors import SpecError

FORMAT = "lapp-pairs"
VERSION = 1


@dataclass
class PairSet:
    segments: dict[str, np.ndarray]  # name -> (P, 2, T, *shape)
    pair_id: np.ndarray
    iteration: np.ndarray
    label: np.ndarray
    votes: np.ndarray
    meta: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        n = len(self.pair_id)
        for name, arr in self.segments.items():
            if arr.ndim < 3 or arr.shape[0] != n or arr.shape[1] != 2:
                raise ValueError(f"segment {name!r} has shape {arr.shape}; expected ({n}, 2, T, ...)")
        if self.label.shape != (n,) or self.votes.shape != (n, 4) or self.iteration.shape != (n,):
            raise ValueError("pair_id, iteration, label and votes must all have one entry per pair")

    def __len__(self) -> int:
        return len(self.pair_id)

    @property
    def segment_length(self) -> int:
        return next(iter(self.segments.values())).shape[2] if self.segments else 0

    @property
    def labelled(self) -> np.ndarray:
        """Boolean mask of pairs with a usable label."""
        return ~np.isnan(self.label)

    @classmethod
    def new(cls, segments: dict[str, np.ndarray], pair_id: np.ndarray | None = None,
            iteration: int | np.ndarray = -1, meta: dict[str, Any] | None = None) -> PairSet:
        n = next(iter(segments.values())).shape[0]
        ids = np.arange(n, dtype=np.int64) if pair_id is None else np.asarray(pair_id, dtype=np.int64)
        its = np.broadcast_to(np.asarray(iteration, dtype=np.int64), (n,)).copy()
        return cls({k: np.asarray(v, dtype=np.float32) for k, v in segments.items()}, ids, its,
                   np.full(n, np.nan, dtype=np.float32), np.zeros((n, 4), dtype=np.int32), dict(meta or {}))

    def subset(self, index: np.ndarray) -> PairSet:
        return PairSet({k: v[index] for k, v in self.segments.items()}, self.pair_id[index],
                       self.iteration[index], self.label[index], self.votes[index], dict(self.meta))

    @staticmethod
    def concat(sets: list[PairSet]) -> PairSet:
        if not sets:
            raise ValueError("nothing to concatenate")
        names = list(sets[0].segments)
        return PairSet({k: np.concatenate([s.segments[k] for s in sets]) for k in names},
                       np.concatenate([s.pair_id for s in sets]), np.concatenate([s.iteration for s in sets]),
                       np.concatenate([s.label for s in sets]), np.concatenate([s.votes for s in sets]),
                       dict(sets[-1].meta))

    def save(self, path: str | Path) -> Path:
        meta = {"format": FORMAT, "version": VERSION, **self.meta}
        arrays = {f"seg.{k}": v for k, v in self.segments.items()}
        arrays.update(pair_id=self.pair_id, iteration=self.iteration, label=self.label, votes=self.votes,
                      meta=np.array(json.dumps(meta)))

        def write(fh: Any) -> None:
            buf = io.BytesIO()
            np.savez(buf, **arrays)
            fh.write(buf.getvalue())

        return atomic_write(path, write)

    @classmethod
    def load(cls, path: str | Path) -> PairSet:
        """Read a pairs file.  It is untrusted input: anything but a sound lapp-pairs file (truncated, empty,
        garbage, other members, wrong dtypes or shapes, pickled objects) is one ``PairsFileError``."""
        path = Path(path)
        try:
            data = np.load(path, allow_pickle=False)  # never unpickle: a pickle can run code
            if not isinstance(data, np.lib.npyio.NpzFile):
                raise PairsFileError(path, None, f"not a {FORMAT} file (a single .npy array, not an .npz)")
            with data:
                return cls(*_read_members(path, data))
        except PairsFileError:
            raise
        except FileNotFoundError:
            raise PairsFileError(path, None, "file not found") from None
        except _UNREADABLE as exc:
            if "pickle" in str(exc).lower():  # numpy's own text would suggest loading it unsafely: never
                what = "it holds an object array" if "object arrays" in str(exc).lower() else \
                    "it is neither an .npz zip nor an .npy array"
                raise PairsFileError(path, None, f"not a {FORMAT} file: {what}; refused rather than unpickled "
                                     "(unpickling can run code)") from None
            raise PairsFileError(path, None, f"cannot read pairs file: truncated, damaged or not a {FORMAT} file "
                                 f"({type(exc).__name__}{_short(exc)})") from None


class PairsFileError(SpecError, ValueError):
    """A pairs file that cannot be read: an input error (exit 2) that names the file; a ValueError as before."""


# what numpy, zipfile and json raise on damaged input; anything else is a bug worth a traceback
# (numpy parses each member's header with tokenize and ast: a damaged header raises their errors too)
_UNREADABLE = (OSError, EOFError, ValueError, TypeError, LookupError, AttributeError, ArithmeticError,
               SyntaxError, NotImplementedError, tokenize.TokenError, zipfile.BadZipFile, zlib.error,
               struct.error, MemoryError, RecursionError)
_REQUIRED = ("meta", "pair_id", "iteration", "label", "votes")


def _printable(text: str, limit: int = 120) -> str:
    """Text from a damaged file, safe to show on one terminal line (no control characters or escapes)."""
    text = "".join(c if c.isprintable() else "?" for c in " ".join(text.split()))
    return text[:limit] + ("..." if len(text) > limit else "")


def _short(exc: BaseException) -> str:
    text = _printable(str(exc))
    return f": {text}" if text else ""


def _array(path: Path, data: Any, name: str, kinds: str, ndim: int | None, what: str) -> np.ndarray:
    arr = data[name]
    if arr.dtype.kind not in kinds or (ndim is not None and arr.ndim != ndim):
        raise PairsFileError(path, _printable(name, 40), f"expected {what}; found {arr.dtype} with shape "
                             f"{arr.shape}")
    return arr


def _read_members(path: Path, data: Any) -> tuple[Any, ...]:
    """The arrays of a lapp-pairs file, checked for kind and shape (PairSet checks they agree)."""
    missing = [name for name in _REQUIRED if name not in data.files]
    if missing:
        raise PairsFileError(path, None, f"not a {FORMAT} file: no {', '.join(missing)}")
    meta_arr = _array(path, data, "meta", "U", 0, "a JSON string")
    meta = json.loads(str(meta_arr))
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        raise PairsFileError(path, "meta", f"not a {FORMAT} file")
    version = meta.get("version", 0)
    if not isinstance(version, int) or version > VERSION:
        raise PairsFileError(path, "meta.version", f"format version {version!r} is not one this lapp reads "
                             f"(up to {VERSION})")
    segs = {}
    for key in data.files:
        if key.startswith("seg."):
            arr = _array(path, data, key, "biuf", None, "a numeric array (P, 2, T, ...)")
            segs[key[4:]] = arr.astype(np.float32, copy=False)
    pair_id = _array(path, data, "pair_id", "iu", 1, "integer ids, shape (P,)").astype(np.int64)
    iteration = _array(path, data, "iteration", "iu", 1, "integers, shape (P,)").astype(np.int64)
    label = _array(path, data, "label", "f", 1, "floats y in {0, 0.5, 1} or NaN, shape (P,)").astype(np.float32)
    votes = _array(path, data, "votes", "iu", 2, "integer counts, shape (P, 4)").astype(np.int32)
    bad = ~np.isnan(label) & ~((label >= 0.0) & (label <= 1.0))
    if bad.any():
        raise PairsFileError(path, "label", f"expected y in [0, 1] (0, 0.5, 1) or NaN; found {label[bad][0]:g}")
    n = len(pair_id)
    for name, arr in segs.items():
        if arr.ndim < 3 or arr.shape[0] != n or arr.shape[1] != 2:
            raise PairsFileError(path, _printable(f"seg.{name}", 40),
                                 f"has shape {arr.shape}; expected ({n}, 2, T, ...)")
    if iteration.shape != (n,) or label.shape != (n,) or votes.shape != (n, 4):
        raise PairsFileError(path, None, f"pair_id, iteration, label and votes must hold one entry per pair "
                             f"({n}); votes must be (P, 4)")
    return segs, pair_id, iteration, label, votes, meta

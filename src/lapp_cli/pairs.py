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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from lapp_cli.io import atomic_write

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
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                if meta.get("format") != FORMAT:
                    raise ValueError(f"{path}: not a {FORMAT} file")
                if meta.get("version", 0) > VERSION:
                    raise ValueError(f"{path}: format version {meta['version']} is newer than this lapp")
                segs = {k[4:]: data[k] for k in data.files if k.startswith("seg.")}
                return cls(segs, data["pair_id"], data["iteration"], data["label"], data["votes"], meta)
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise ValueError(f"{path}: cannot read pairs file ({exc})") from None

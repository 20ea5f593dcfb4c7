"""Replay: labels from a saved labelled pairs file, matched by pair_id (reproduces a run without paying)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lapp_cli.labels.base import LabelBatch, LabelContext, LabelCounts
from lapp_cli.labels.vote import majority
from lapp_cli.pairs import PairSet


class ReplayLabeller:
    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.name = f"replay:{self.path}"
        self.saved = PairSet.load(self.path)
        self._row = {int(pid): i for i, pid in enumerate(self.saved.pair_id)}

    def label(self, pairs: PairSet, context: LabelContext | None = None) -> LabelBatch:
        rows = np.array([self._row.get(int(pid), -1) for pid in pairs.pair_id], dtype=np.int64)
        found = rows >= 0
        self._check_same_segments(pairs, rows, found)
        label = np.full(len(pairs), np.nan, dtype=np.float32)
        votes = np.zeros((len(pairs), 4), dtype=np.int32)
        label[found] = self.saved.label[rows[found]]
        votes[found] = self.saved.votes[rows[found]]
        counts = LabelCounts(pairs=len(pairs), missing=int((~found).sum()))
        counts.dropped = int(np.isnan(label).sum())
        # the final label of each pair, read back from y (0 / 1 / 0.5) or, when dropped, from its votes
        for y, k in ((0.0, 0), (1.0, 1), (0.5, 2)):
            counts.final[k] = int((label == y).sum())
        winner, _ = majority(votes, np.random.default_rng(0))
        counts.final[3] = int((np.isnan(label) & (winner == 3)).sum())
        for k in range(4):
            counts.samples[k] = int(votes[:, k].sum())
        if context is not None and context.progress is not None:
            context.progress(len(pairs), len(pairs))
        batch = LabelBatch(pairs.pair_id.copy(), label, votes, counts, self.name)
        if counts.missing:
            batch.notes.append(f"{counts.missing} pair(s) not found in {self.path}: left unlabelled")
        return batch

    def _check_same_segments(self, pairs: PairSet, rows: np.ndarray, found: np.ndarray) -> None:
        """A pair id must name the same segments as in the saved file, or the replay is meaningless."""
        for name in set(pairs.segments) & set(self.saved.segments):
            a, b = pairs.segments[name][found], self.saved.segments[name][rows[found]]
            if a.shape != b.shape or not np.allclose(a, b, equal_nan=True):
                bad = pairs.pair_id[found][0] if a.shape != b.shape else \
                    pairs.pair_id[found][~np.isclose(a, b, equal_nan=True).reshape(len(a), -1).all(axis=1)][0]
                raise ValueError(f"replay: pair {int(bad)} holds different {name!r} data than in {self.path}")

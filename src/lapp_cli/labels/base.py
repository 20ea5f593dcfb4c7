"""The labeller interface and what a labelling call returns."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from lapp_cli.labels.vote import majority, to_y
from lapp_cli.pairs import PairSet

LABEL_NAMES = ("0 (first better)", "1 (second better)", "2 (equal)", "3 (incomparable)")


class LabellerError(RuntimeError):
    """A problem no retry can fix (missing API key, unknown model, rejected credentials).

    ``key`` names the setting to fix (e.g. ``llm.api_key_env``); the message never holds the key itself."""

    def __init__(self, message: str, key: str | None = None) -> None:
        super().__init__(message)
        self.key = key


@dataclass
class LabelCounts:
    """Per-run tallies. ``final`` counts the voted label of each pair; ``samples`` every valid reply value."""

    final: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    samples: list[int] = field(default_factory=lambda: [0, 0, 0, 0])
    pairs: int = 0
    dropped: int = 0  # pairs without a usable label (incomparable, failed prompt, budget, missing)
    ties: int = 0
    replies: int = 0  # replies read (fresh or cached)
    errors: int = 0  # replies that were not a valid list (those samples do not vote)
    failed_prompts: int = 0  # prompts with no valid reply at all: their pairs are dropped
    request_errors: int = 0  # requests that failed after all retries
    retries: int = 0
    requests: int = 0  # API calls that returned
    cache_hits: int = 0  # replies served from the cache
    budget_skipped: int = 0  # prompts not sent because of max_cost_usd
    missing: int = 0  # replay: pairs not in the label file

    def add(self, other: LabelCounts) -> LabelCounts:
        for name, value in vars(other).items():
            mine = getattr(self, name)
            merged = [a + b for a, b in zip(mine, value, strict=True)] if isinstance(value, list) else mine + value
            setattr(self, name, merged)
        return self

    def as_dict(self) -> dict[str, Any]:
        return {k: (list(v) if isinstance(v, list) else v) for k, v in vars(self).items()}


@dataclass
class LabelBatch:
    """Labels for a PairSet, row for row: ``label`` y in {0, 0.5, 1} or NaN (dropped), ``votes`` (P, 4)."""

    pair_id: np.ndarray
    label: np.ndarray
    votes: np.ndarray
    counts: LabelCounts
    labeller: str
    prompt_tokens: int = 0
    completion_tokens: int = 0
    cost_usd: float | None = 0.0  # None = cost unknown (model not in the price map and no TOML prices)
    cached_cost_usd: float | None = 0.0  # what the cache hits cost when they were first paid
    agreement: float | None = None  # share of decided pairs where the scripted teacher agrees
    agreement_pairs: int = 0
    budget_hit: bool = False
    last_error: str = ""  # type (and HTTP status) of the last failed request: never its message
    notes: list[str] = field(default_factory=list)

    @property
    def usable(self) -> int:
        """Pairs with a label a predictor can fit on (0, 1 or 2); the rest are dropped."""
        return int((~np.isnan(self.label)).sum())

    def apply(self, pairs: PairSet) -> PairSet:
        """A copy of ``pairs`` with these labels and votes, and a summary in ``meta['labels']``."""
        if not np.array_equal(pairs.pair_id, self.pair_id):
            raise ValueError("label batch does not match the pairs (pair ids differ)")
        out = pairs.subset(np.arange(len(pairs)))
        out.label, out.votes = self.label.astype(np.float32), self.votes.astype(np.int32)
        out.meta = {**pairs.meta, "labels": self.summary()}
        return out

    def summary(self) -> dict[str, Any]:
        return {"labeller": self.labeller, "counts": self.counts.as_dict(), "prompt_tokens": self.prompt_tokens,
                "completion_tokens": self.completion_tokens, "cost_usd": self.cost_usd,
                "agreement": self.agreement, "budget_hit": self.budget_hit, "notes": list(self.notes)}


@dataclass
class LabelContext:
    """What a labelling call may use besides the pairs."""

    iteration: int = -1
    progress: Callable[[int, int], None] | None = None  # (done, total) prompts or pairs


class Labeller(Protocol):
    name: str

    def label(self, pairs: PairSet, context: LabelContext | None = None) -> LabelBatch: ...


def batch_from_votes(pairs: PairSet, votes: np.ndarray, rng: np.random.Generator, labeller: str,
                     counts: LabelCounts | None = None) -> tuple[LabelBatch, np.ndarray]:
    """Vote, map to y and tally. Returns the batch and the winning label per pair (-1 = none)."""
    counts = counts or LabelCounts()
    winner, ties = majority(votes, rng)
    y = to_y(winner)
    counts.pairs += len(pairs)
    counts.ties += int(ties.sum())
    for k in range(4):
        counts.final[k] += int((winner == k).sum())
    counts.dropped += int(np.isnan(y).sum())
    return LabelBatch(pairs.pair_id.copy(), y, votes.astype(np.int32), counts, labeller), winner


def agreement_rate(winner: np.ndarray, reference: np.ndarray) -> tuple[float | None, int]:
    """Share of pairs where both decided (0 or 1) and agree; None when no pair was decided by both."""
    both = np.isin(winner, (0, 1)) & np.isin(reference, (0, 1))
    n = int(both.sum())
    return (float((winner[both] == reference[both]).mean()) if n else None), n

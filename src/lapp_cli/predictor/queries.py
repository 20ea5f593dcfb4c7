"""Active pair selection: which sampled pairs the labeller is asked about, and how many per round.

Every iteration ``preference.queries.candidates`` times as many pairs are sampled as will be asked about;
a query rule scores them from the ensemble members' preference probabilities and the best are kept
(``choose``), after a ``uniform_share`` taken at random.  Built-in rules (``QUERY_RULES``; installed
packages add more through the ``lapp.query_rules`` entry-point group), each ``fn(probs, rng) -> scores``
with ``probs`` (C, P) the probability each of C members gives that a pair's segment 1 is preferred and
higher scores asked first:

- ``uniform``: random scores (today's behaviour, and B-Pref's baseline).
- ``disagreement``: the members' spread (standard deviation) of that probability (imitation's active
  selection, PEBBLE's disagreement sampling).
- ``entropy``: the binary entropy of the ensemble mean: the pairs the ensemble is least sure of.

``QueryPlan`` is the query schedule: pairs per iteration decaying by ``decay`` after every relabel round,
and, with ``stop_after_stable``, no questions while the predictor is stable (accuracy steady, members
agreeing on the candidates), asked again once the members disagree on the policy's new segments.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from lapp_cli.registry import Registry, close_match
from lapp_cli.spec.errors import SpecProblem

if TYPE_CHECKING:
    from lapp_cli.pairs import PairSet
    from lapp_cli.predictor.reward import PreferenceReward
    from lapp_cli.spec.models import PreferenceSpec, QuerySpec, TaskSpec

QUERY_RULES = Registry("query rule")


@QUERY_RULES.register()
def uniform(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pairs in random order: every candidate is as likely to be asked about."""
    return rng.random(probs.shape[1])


@QUERY_RULES.register()
def disagreement(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The members' standard deviation of the preference probability: where they disagree most."""
    return probs.std(axis=0)


@QUERY_RULES.register()
def entropy(probs: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Binary entropy of the ensemble's mean preference probability: the closest to a coin flip."""
    p = np.clip(probs.mean(axis=0), 1e-9, 1 - 1e-9)
    return -(p * np.log(p) + (1 - p) * np.log(1 - p))


QUERY_RULES.accept_plugins("lapp.query_rules")


def pair_probabilities(committee: PreferenceReward, pairs: PairSet) -> np.ndarray:
    """(C, P): each member's probability that segment 1 of a pair is preferred (Bradley-Terry on the
    members' segment returns), from the pairs' named arrays."""
    import torch

    features = np.asarray(committee.features(pairs.segments), dtype=np.float32)  # (P, 2, T, D)
    p, _, t, d = features.shape
    returns = committee.member_segment_rewards(features.reshape(2 * p, t, d)).sum(-1).reshape(-1, p, 2)
    return torch.sigmoid(returns[..., 1] - returns[..., 0]).double().cpu().numpy()


def choose(scores: np.ndarray, n: int, uniform_share: float, rng: np.random.Generator) -> np.ndarray:
    """Indices of ``n`` candidates: ``round(uniform_share * n)`` at random, the rest by score, highest
    first (ties in candidate order).  Sorted, so the chosen pairs keep their sampling order."""
    n = min(n, len(scores))
    at_random = min(n, round(uniform_share * n))
    picked = rng.choice(len(scores), size=at_random, replace=False) if at_random else np.zeros(0, np.int64)
    rest = np.setdiff1d(np.arange(len(scores)), picked)
    best = rest[np.argsort(-scores[rest], kind="stable")[: n - at_random]]
    return np.sort(np.concatenate([picked, best]).astype(np.int64))


def select_queries(candidates: PairSet, n: int, queries: QuerySpec, committee: PreferenceReward | None,
                   rng: np.random.Generator) -> tuple[np.ndarray, float | None]:
    """(indices of the ``n`` candidates to ask about, the members' mean disagreement over all candidates).

    Without a committee (no predictor fitted yet) the choice is uniform and the disagreement unknown."""
    if committee is None or len(candidates) == 0:
        scores = rng.random(len(candidates))
        return choose(scores, n, queries.uniform_share, rng), None
    probs = pair_probabilities(committee, candidates)
    entry = QUERY_RULES.get(queries.rule)
    scores = np.asarray(entry.fn(probs, rng, **entry.params), dtype=np.float64)
    if scores.shape != (len(candidates),) or not np.isfinite(scores).all():
        raise ValueError(f"query rule {queries.rule!r} ({entry.source}) returned scores of shape "
                         f"{scores.shape}; expected ({len(candidates)},) finite numbers")
    return choose(scores, n, queries.uniform_share, rng), float(probs.std(axis=0).mean())


@dataclass
class QueryPlan:
    """The query schedule's state (kept in checkpoints): how many pairs an iteration asks about now."""

    rounds: int = 0  # relabel rounds applied
    asking: bool = True
    stable_rounds: int = 0  # stable rounds in a row
    last_accuracy: float | None = None
    disagreement_sum: float = 0.0  # this round's candidate disagreement, summed over its iterations
    disagreement_n: int = 0

    def pairs_per_iteration(self, pref: PreferenceSpec) -> int:
        return decayed(pref, self.rounds) if self.asking else 0

    def observe(self, value: float | None) -> None:
        """One iteration's mean candidate disagreement (None: no committee yet)."""
        if value is not None:
            self.disagreement_sum += value
            self.disagreement_n += 1

    @property
    def disagreement(self) -> float | None:
        return self.disagreement_sum / self.disagreement_n if self.disagreement_n else None

    def end_round(self, queries: QuerySpec, val_accuracy: float | None) -> None:
        """A relabel round was applied: decay, and count it towards stopping when the predictor is stable."""
        self.rounds += 1
        accuracy_steady = (val_accuracy is not None and self.last_accuracy is not None
                           and math.isfinite(val_accuracy)
                           and abs(val_accuracy - self.last_accuracy) <= queries.stable_accuracy)
        agreeing = self.disagreement is not None and self.disagreement < queries.stable_disagreement
        self.stable_rounds = self.stable_rounds + 1 if accuracy_steady and agreeing else 0
        if val_accuracy is not None and math.isfinite(val_accuracy):
            self.last_accuracy = val_accuracy
        if queries.stop_after_stable and self.stable_rounds >= queries.stop_after_stable:
            self.asking = False
        self.disagreement_sum, self.disagreement_n = 0.0, 0

    def probe(self, queries: QuerySpec, disagreement: float | None) -> bool:
        """While not asking: the members' disagreement on fresh candidates; asking resumes above the
        threshold.  Returns whether it resumed."""
        if self.asking or disagreement is None or disagreement < queries.stable_disagreement:
            return False
        self.asking, self.stable_rounds = True, 0
        return True

    def to_state(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_state(cls, state: Any) -> QueryPlan:
        """From a checkpoint; TypeError for a damaged entry (a crafted file cannot smuggle in objects)."""
        if not isinstance(state, dict):
            raise TypeError("queries is not a dictionary")
        plan = cls()
        kinds = {"rounds": (int,), "asking": (bool,), "stable_rounds": (int,), "last_accuracy": (float, type(None)),
                 "disagreement_sum": (float, int), "disagreement_n": (int,)}
        for name, allowed in kinds.items():
            if name in state:
                value = state[name]
                if type(value) not in allowed:
                    raise TypeError(f"queries.{name} is {type(value).__name__}")
                setattr(plan, name, value)
        return plan


def decayed(pref: PreferenceSpec, rounds: int) -> int:
    """Pairs per iteration after ``rounds`` relabel rounds of decay (never below the floor)."""
    q = pref.queries
    if q.decay == 1.0:
        return pref.pairs_per_iteration
    return max(q.min_pairs_per_iteration, round(pref.pairs_per_iteration * q.decay ** rounds))


def planned_pairs(pref: PreferenceSpec, iterations: int) -> int:
    """Pairs a whole run of ``iterations`` labels under the schedule: the initial set, then every
    relabel_interval iterations that many iterations' pairs, decaying round by round (an upper bound when
    ``stop_after_stable`` may stop asking)."""
    rounds = iterations // pref.relabel_interval
    return pref.initial_pairs + sum(pref.relabel_interval * decayed(pref, r) for r in range(rounds))


def problems(spec: TaskSpec) -> list[SpecProblem]:
    """``preference.queries.rule`` names an installed query rule."""
    rule = spec.preference.queries.rule
    if rule in QUERY_RULES:
        return []
    return [SpecProblem(("preference", "queries", "rule"), f"unknown query rule {rule!r}"
                        f"{close_match(rule, QUERY_RULES)}; installed: {', '.join(QUERY_RULES)}")]

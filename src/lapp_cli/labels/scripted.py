"""The scripted teacher: ranks two segments by the task's criteria, computed from the named state.

A segment's score is ``sum_i weight_i * metric_i(segment)``, where a term with a gate only counts when
``gate_metric(segment) >= gate_min`` (e.g. tracking counts only once the robot stays upright); while the
gate is closed the metric reads ``gate_fallback`` (0 by default: the term is left out).  The metrics
come from the one registry in ``lapp_cli.metrics``; this module defines none.

B-Pref's imperfect teachers (Lee et al., 2021), applied in this order:

- myopic (gamma < 1): the score becomes a discounted sum over steps, weight gamma^(T-1-t) on step t.  A
  metric is a whole-segment number, so its per-step part is read off by telescoping prefixes:
  r_t = (t+1) m(seg[:t+1]) - t m(seg[:t]); for a per-step mean this is exactly that step's value, and with
  gamma = 1 the discounted sum divided by T gives back the plain score;
- skip: both scores below ``skip`` -> label 3 (incomparable, dropped);
- equal: |score difference| below ``equal`` -> label 2 (y = 0.5);
- stochastic (beta): P(second preferred) = sigmoid(beta * (s1 - s0)), sampled; beta None = always the
  higher score;
- mistake (epsilon): a decided label (0 or 1) is flipped with probability epsilon.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from lapp_cli.labels.base import LabelBatch, LabelContext, LabelCounts, batch_from_votes
from lapp_cli.metrics.library import compute
from lapp_cli.pairs import PairSet
from lapp_cli.spec.models import TaskSpec, TeacherSpec


class ScriptedTeacher:
    def __init__(self, teacher: TeacherSpec, dt: float, seed: int = 0) -> None:
        if not teacher.criteria:
            raise ValueError("the scripted teacher needs [teacher.criteria.NAME] tables in the task file")
        self.teacher, self.dt = teacher, dt
        self.rng = np.random.default_rng(seed)

    def score(self, segments: Mapping[str, np.ndarray]) -> np.ndarray:
        """(B,) score of a batch of segments ``name -> (B, T, ...)`` (no discounting)."""
        total: np.ndarray | None = None
        for crit in self.teacher.criteria:
            value = compute(crit.metric, segments, self.dt, crit.params)
            if crit.gate is not None:
                is_open = compute(crit.gate, segments, self.dt, crit.gate_params) >= crit.gate_min
                value = np.where(is_open, value, crit.gate_fallback)
            term = crit.weight * value
            total = term if total is None else total + term
        assert total is not None
        return np.nan_to_num(total, nan=0.0)

    def returns(self, segments: Mapping[str, np.ndarray]) -> np.ndarray:
        """(B,) score with the myopic discount applied."""
        gamma = self.teacher.gamma
        if gamma >= 1.0:
            return self.score(segments)
        T = next(iter(segments.values())).shape[1]
        cumulative = np.stack([k * self.score({n: v[:, :k] for n, v in segments.items()})
                               for k in range(1, T + 1)], axis=1)  # (B, T): k * m(first k steps)
        per_step = np.diff(cumulative, axis=1, prepend=0.0)
        weights = gamma ** np.arange(T - 1, -1, -1, dtype=np.float64)
        return (per_step * weights).sum(axis=1) / T

    def pair_scores(self, pairs: PairSet) -> np.ndarray:
        """(P, 2) returns of both segments of each pair."""
        first = {n: v[:, 0] for n, v in pairs.segments.items()}
        second = {n: v[:, 1] for n, v in pairs.segments.items()}
        return np.stack([self.returns(first), self.returns(second)], axis=1)

    def ideal(self, pairs: PairSet) -> np.ndarray:
        """Noise-free preference per pair: 0, 1, or 2 for an exact tie (used to measure agreement)."""
        s = self.pair_scores(pairs)
        return np.where(s[:, 1] > s[:, 0], 1, np.where(s[:, 0] > s[:, 1], 0, 2)).astype(np.int64)

    def preferences(self, pairs: PairSet) -> np.ndarray:
        """Label per pair in {0, 1, 2, 3} with the configured teacher noise."""
        t = self.teacher
        s = self.pair_scores(pairs)
        diff = s[:, 1] - s[:, 0]
        if t.beta is None:
            label = np.where(diff > 0, 1, np.where(diff < 0, 0, 2))
        else:
            p_second = 1.0 / (1.0 + np.exp(-np.clip(t.beta * diff, -60, 60)))
            label = (self.rng.random(len(diff)) < p_second).astype(np.int64)
        flip = self.rng.random(len(diff)) < t.epsilon
        label = np.where(flip & (label < 2), 1 - label, label)
        if t.equal > 0:
            label = np.where(np.abs(diff) < t.equal, 2, label)
        if t.skip is not None:
            label = np.where(s.max(axis=1) < t.skip, 3, label)
        return label.astype(np.int64)


class ScriptedLabeller:
    """The offline labeller: one vote per pair from the scripted teacher."""

    name = "scripted"

    def __init__(self, spec: TaskSpec, seed: int | None = None) -> None:
        self.spec = spec
        seed = spec.teacher.seed if seed is None else seed
        self.seed = spec.sim.seed if seed is None else seed
        self.teacher = ScriptedTeacher(spec.teacher, spec.sim.policy_dt, self.seed)
        self.rng = np.random.default_rng(self.seed + 1)

    def label(self, pairs: PairSet, context: LabelContext | None = None) -> LabelBatch:
        if "dt" in pairs.meta:
            self.teacher.dt = float(pairs.meta["dt"])
        label = self.teacher.preferences(pairs) if len(pairs) else np.zeros(0, dtype=np.int64)
        votes = np.zeros((len(pairs), 4), dtype=np.int32)
        votes[np.arange(len(pairs)), label] = 1
        counts = LabelCounts()
        counts.replies = len(pairs)
        for k in range(4):
            counts.samples[k] += int((label == k).sum())
        batch, _ = batch_from_votes(pairs, votes, self.rng, self.name, counts)
        if context is not None and context.progress is not None:
            context.progress(len(pairs), len(pairs))
        return batch

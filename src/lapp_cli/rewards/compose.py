"""Compose the env reward of a task from its ``[reward]`` table.

Convention: per policy step, ``r_E = sum over terms of weight * term(state, **params)``.  The weights are
per-step values as the paper's appendix gives them; nothing is multiplied by dt.  Terms whose weight is 0
are dropped at construction.

``__call__`` also adds each term's weighted contribution to a per-env episode sum; the env wrapper reads and
clears the sums of finished envs with ``episode_sums_and_reset(ids)`` for its log info.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from lapp_cli.rewards.registry import REWARD_TERMS

if TYPE_CHECKING:
    from torch import Tensor

    from lapp_cli.spec.models import RewardTermSpec


@dataclass(frozen=True)
class ResolvedTerm:
    name: str
    fn: Callable[..., Tensor]
    weight: float
    params: dict[str, Any]
    requires: tuple[str, ...]


class RewardComposer:
    def __init__(self, reward_specs: Mapping[str, RewardTermSpec], dt: float) -> None:
        """Resolve every term's parameters against the registry once (raises on unknown names/params)."""
        self.dt = dt
        self.terms: list[ResolvedTerm] = []
        for name, spec in reward_specs.items():
            entry = REWARD_TERMS.get(name)
            params = entry.resolve_params(spec.params)
            if spec.weight != 0.0:
                self.terms.append(ResolvedTerm(name, entry.fn, float(spec.weight), params, entry.requires))
        self._sums: dict[str, Tensor] = {}
        self._steps: Tensor | None = None

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.terms]

    @property
    def requires(self) -> tuple[str, ...]:
        """Every state variable some term reads, in first-use order."""
        return tuple(dict.fromkeys(n for t in self.terms for n in t.requires))

    def __call__(self, state: Mapping[str, Tensor]) -> tuple[Tensor, dict[str, Tensor]]:
        """Return (total (num_envs,), {name: weight * term}) and add the contributions to the episode sums."""
        per_term = {t.name: t.weight * t.fn(state, **t.params) for t in self.terms}
        values = list(per_term.values())
        if not values:
            raise ValueError("the task's [reward] table has no term with a non-zero weight")
        total = values[0].clone()
        for v in values[1:]:
            total += v
        if self._steps is None:
            self._sums = {name: v.detach().clone() for name, v in per_term.items()}
            self._steps = total.detach() * 0 + 1
        else:
            for name, v in per_term.items():
                self._sums[name] += v.detach()
            self._steps += 1
        return total, per_term

    def episode_sums_and_reset(self, ids: Tensor, per_second: bool = False) -> dict[str, Tensor]:
        """Episode sums of each weighted term for envs ``ids`` (indices or a bool mask), then clear them.

        ``per_second=True`` divides by each episode's duration (steps * dt), so episodes of different
        lengths compare.  Before the first step there is nothing to report: ``{}``.
        """
        if self._steps is None:
            return {}
        out = {}
        steps = self._steps[ids].clamp(min=1)
        for name, sums in self._sums.items():
            out[name] = sums[ids] / (steps * self.dt) if per_second else sums[ids].clone()
            sums[ids] = 0.0
        self._steps[ids] = 0.0
        return out

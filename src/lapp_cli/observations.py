"""The policy (and critic) observation: named state entries, flattened, scaled, concatenated in order.

Each entry becomes ``(x + u) * scale`` with ``u ~ U(-noise, noise)`` when noise is on (training) and
``u = 0`` otherwise (evaluation, export).  ``layout`` records where each entry sits, for the export JSON.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, NamedTuple

if TYPE_CHECKING:
    from torch import Generator, Tensor

    from lapp_cli.spec.models import ObsTerm
    from lapp_cli.state import StateVar


class ObsSlice(NamedTuple):
    name: str
    start: int
    size: int
    scale: float


class ObservationBuilder:
    def __init__(self, terms: Sequence[ObsTerm], generator: Generator | None = None, *,
                 schema: Mapping[str, StateVar]) -> None:
        """``terms`` in order, sized by the robot family's ``schema``; unknown state names raise ``KeyError``.
        ``generator`` seeds the noise."""
        if not terms:
            raise ValueError("an observation needs at least one term")
        self.layout: list[ObsSlice] = []
        self._noise: list[float] = []
        start = 0
        for term in terms:
            if term.name not in schema:
                raise KeyError(f"unknown state variable {term.name!r}; known: {', '.join(sorted(schema))}")
            size = schema[term.name].size
            self.layout.append(ObsSlice(term.name, start, size, float(term.scale)))
            self._noise.append(float(term.noise))
            start += size
        self.dim = start
        self.generator = generator

    @property
    def has_noise(self) -> bool:
        return any(n > 0 for n in self._noise)

    def __call__(self, state: Mapping[str, Tensor], noise: bool) -> Tensor:
        """Observation (num_envs, dim) from ``state``; adds the uniform noise only when ``noise``."""
        import torch  # lazily: this module's layout is usable without torch

        first = state[self.layout[0].name]
        num_envs = first.shape[0]
        out = torch.empty(num_envs, self.dim, dtype=first.dtype, device=first.device)
        for (name, start, size, scale), half_width in zip(self.layout, self._noise, strict=True):
            x = state[name].reshape(num_envs, -1)
            if x.shape[1] != size:
                raise ValueError(f"state {name!r} has {x.shape[1]} values per env, the registry says {size}")
            if noise and half_width > 0:
                u = torch.rand(num_envs, size, generator=self.generator, dtype=x.dtype, device=x.device)
                x = x + (2 * u - 1) * half_width
            out[:, start:start + size] = x * scale
        return out

"""The one small interface every simulator backend implements.

A backend steps physics and fills the named state (see ``lapp_cli.state``).  It computes no rewards and no
observations: those are built from ``state`` by the registries above it, so every backend gets them free.

Step protocol (the env wrapper drives it):

1. ``step(actions)`` applies the actions for ``decimation`` physics steps and refreshes ``state``.  Envs
   that terminated or timed out are flagged in the result but **not yet reset**, so rewards and segment
   capture see their final state.
2. The wrapper computes rewards etc., then calls ``reset(ids)`` for the finished envs.
"""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    from torch import Tensor

    from lapp_cli.spec.errors import SpecProblem
    from lapp_cli.spec.models import SimSpec


@dataclass
class StepResult:
    terminated: Tensor  # bool (num_envs,): fell / hit a termination condition / invalid physics
    time_outs: Tensor  # bool (num_envs,): episode length reached (bootstrap the value)
    info: dict[str, Any] = field(default_factory=dict)  # e.g. {"nan_resets": int}

    @property
    def dones(self) -> Tensor:
        return self.terminated | self.time_outs


@runtime_checkable
class Backend(Protocol):
    num_envs: int
    num_actions: int
    dt: float  # policy step, seconds (physics dt x decimation)
    device: str  # where ``state`` lives ("cpu" for the MuJoCo and PyBullet backends)
    state: dict[str, Tensor]  # live named state, each (num_envs, *shape), float32 torch tensors on ``device``

    def __init__(self, sim: SimSpec, device: str = "cpu", reads: Collection[str] | None = None) -> None:
        """``reads``: the state entries the task reads (None: every entry of the robot family's schema); a
        backend may keep and fill only those and what they need (``Family.closure``)."""

    @classmethod
    def check_supported(cls, sim: SimSpec) -> list[SpecProblem]:
        """What of ``sim`` this backend cannot build, one problem per key (``[]``: it builds all of it).
        Asked when a task naming this backend is loaded, before any simulator starts, so it must be cheap."""

    def reset(self, ids: Tensor | None = None) -> None:
        """Reset the given envs (all when None) and refresh their entries of ``state``."""

    def step(self, actions: Tensor) -> StepResult:
        """Advance one policy step with actions (num_envs, num_actions)."""

    def ground_height(self, x: Tensor, y: Tensor) -> Tensor:
        """Exact terrain height under world points (x, y)."""

    def close(self) -> None: ...

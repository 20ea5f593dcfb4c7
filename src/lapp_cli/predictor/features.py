"""Predictor inputs: named state arrays -> one feature vector per step.

One function serves both sides: training (pair files, arrays (P, 2, T, *shape)) and inference (live state,
(num_envs, *shape), or history windows (num_envs, L, *shape)).  Only the trailing ``*shape`` of each
variable is flattened, so any leading axes pass through.  Works on numpy arrays and torch tensors alike;
tensors stay on their device (nothing is copied to the host).

Order of the features: the ``state.predictor`` variables (each restricted to ``predictor_components``
where given), then the policy observation terms (scaled, never noised) if ``predictor_include_obs``, then
the action if ``predictor_include_action``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from lapp_cli.state import schema_for

if TYPE_CHECKING:
    from lapp_cli.spec.models import ObservationSpec, StateSpec
    from lapp_cli.state import StateVar

ACTION_VARIABLE = "actions"


@dataclass(frozen=True)
class FeatureEntry:
    name: str  # state variable
    shape: tuple[int, ...]  # its shape, from the robot family's schema
    labels: tuple[str, ...]  # its components' names along the last axis (may be empty)
    components: tuple[int, ...] | None  # indices into the flattened variable; None = all
    scale: float = 1.0

    @property
    def full_size(self) -> int:
        return math.prod(self.shape)

    @property
    def size(self) -> int:
        return len(self.components) if self.components is not None else self.full_size


@dataclass(frozen=True)
class FeatureLayout:
    entries: tuple[FeatureEntry, ...]

    @classmethod
    def from_spec(cls, state: StateSpec, observation: ObservationSpec | None = None,
                  schema: Mapping[str, StateVar] | None = None) -> FeatureLayout:
        """``schema``: the robot family's state (None: the default robot's, as ``[sim] robot`` defaults)."""
        schema = schema if schema is not None else schema_for()

        def describe(name: str) -> StateVar:
            if name not in schema:
                raise KeyError(f"unknown state variable {name!r}; known: {', '.join(sorted(schema))}")
            return schema[name]

        def entry(name: str, components: tuple[int, ...] | None, scale: float = 1.0) -> FeatureEntry:
            var = describe(name)
            return FeatureEntry(name, var.shape, var.labels, components, scale)

        entries: list[FeatureEntry] = []
        for name in state.predictor:
            var = describe(name)
            picked = state.predictor_components.get(name)
            if picked is not None:
                bad = [i for i in picked if not 0 <= i < var.size]
                if bad or not picked:
                    raise ValueError(f"predictor_components[{name!r}] = {picked}: indices must lie in "
                                     f"0..{var.size - 1} and not be empty")
            entries.append(entry(name, None if picked is None else tuple(picked)))
        for name in state.predictor_components:
            describe(name)  # a misspelt name is an error; a real one the predictor does not use is ignored
        if state.predictor_include_obs:
            if observation is None:
                raise ValueError("predictor_include_obs is set: pass the observation spec")
            entries += [entry(t.name, None, float(t.scale)) for t in observation.policy]
        if state.predictor_include_action:
            entries.append(entry(ACTION_VARIABLE, None))
        if not entries:
            raise ValueError("the predictor has no inputs: state.predictor is empty")
        return cls(tuple(entries))

    @property
    def dim(self) -> int:
        return sum(e.size for e in self.entries)

    @property
    def variables(self) -> list[str]:
        """The state variables a segment or history buffer must hold for these features."""
        return list(dict.fromkeys(e.name for e in self.entries))

    def names(self) -> list[str]:
        """One readable name per feature column, e.g. ``base_lin_vel.x``."""
        out = []
        for e in self.entries:
            size = e.full_size
            idx = e.components if e.components is not None else range(size)
            labels = e.labels if len(e.labels) == size else tuple(str(i) for i in range(size))
            out += [f"{e.name}.{labels[i]}" if size > 1 else e.name for i in idx]
        return out

    def assemble(self, arrays: Mapping[str, Any]) -> Any:
        """Features (..., dim) from arrays ``name -> (..., *shape)``; numpy in, numpy out; torch in, torch out."""
        missing = [n for n in self.variables if n not in arrays]
        if missing:
            raise KeyError(f"predictor inputs missing from the data: {missing} (have: {sorted(arrays)})")
        parts = []
        for e in self.entries:
            x = arrays[e.name]
            nd = len(e.shape)
            if tuple(x.shape[x.ndim - nd:]) != e.shape:
                raise ValueError(f"{e.name!r} has trailing shape {tuple(x.shape[x.ndim - nd:])}, "
                                 f"expected {e.shape}")
            x = x.reshape(*x.shape[:x.ndim - nd], e.full_size)
            if e.components is not None:
                x = _pick(x, e.components)
            parts.append(x * e.scale if e.scale != 1.0 else x)
        return _concat(parts)

    def to_json(self) -> list[dict[str, Any]]:
        return [{"name": e.name, "shape": list(e.shape), "labels": list(e.labels),
                 "components": None if e.components is None else list(e.components), "scale": e.scale}
                for e in self.entries]

    @classmethod
    def from_json(cls, data: Sequence[Mapping[str, Any]]) -> FeatureLayout:
        """A saved layout; one saved before layouts kept their shapes is the Go2's (the only robot then)."""
        old = schema_for("go2")
        return cls(tuple(FeatureEntry(
            d["name"], tuple(int(x) for x in d["shape"]) if "shape" in d else old.describe(d["name"]).shape,
            tuple(str(x) for x in d["labels"]) if "labels" in d else old.describe(d["name"]).labels,
            None if d["components"] is None else tuple(int(c) for c in d["components"]), float(d["scale"]))
            for d in data))


_INDEX: dict[tuple[tuple[int, ...], Any], Any] = {}  # (components, device) -> index tensor on that device


def _pick(x: Any, components: tuple[int, ...]) -> Any:
    """``x[..., components]``; for a tensor with an index tensor kept on its device, so a live step does not
    build the index on the host and copy it over every time."""
    if not hasattr(x, "detach"):
        return x[..., list(components)]
    import torch

    key = (components, x.device)
    index = _INDEX.get(key)
    if index is None:
        index = _INDEX[key] = torch.tensor(components, dtype=torch.long, device=x.device)
    return x.index_select(-1, index)


def _concat(parts: list[Any]) -> Any:
    if hasattr(parts[0], "detach"):  # torch tensors
        import torch

        return torch.cat([p.to(torch.float32) for p in parts], dim=-1)
    import numpy as np

    return np.concatenate([np.asarray(p, dtype=np.float32) for p in parts], axis=-1)

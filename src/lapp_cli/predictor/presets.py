"""Named model sizes: PreferenceSpec overrides.  "paper" is the paper's network; "cpu" is sized so the
ensemble's reward costs well under a third of a MuJoCo env step on a 2-core CPU (see
``benchmarks/bench_predictor.py`` and its table in docs/benchmarks.md)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from lapp_cli.spec.models import PreferenceSpec

PRESETS: dict[str, dict[str, Any]] = {
    "paper": {"layers": 6, "embed_dim": 128, "heads": 8},
    "cpu": {"layers": 2, "embed_dim": 32, "heads": 4},
}


def apply_preset(spec: PreferenceSpec, name: str) -> PreferenceSpec:
    """A validated copy of ``spec`` with the preset's sizes."""
    if name not in PRESETS:
        raise KeyError(f"unknown predictor preset {name!r}; known: {', '.join(PRESETS)}")
    return type(spec).model_validate({**spec.model_dump(), **PRESETS[name]})

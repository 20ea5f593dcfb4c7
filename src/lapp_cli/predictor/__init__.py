"""Preference predictor: reward networks, the ensemble fit (paper Algorithm 1), and ``PreferenceReward``.

Importing this package is cheap; torch loads when one of the names below is first used.
"""

from __future__ import annotations

import importlib
from typing import Any

_EXPORTS = {
    "FeatureLayout": "features",
    "PRESETS": "presets", "apply_preset": "presets",
    "FitReport": "report", "MemberReport": "report", "should_stop": "report", "stop_epoch": "report",
    "select_members": "report",
    "NetConfig": "networks",
    "PreferenceReward": "reward", "RewardStream": "reward",
    "fit_ensemble": "fitting", "fit_pairs": "fitting",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)

"""Profiles: one switch that sets a group of keys.  ``profile = "paper"`` makes a run the paper's method.

A profile is a layer between the task files and ``--set``: it wins over what the task files say (the
cadence task's 4 heads become the paper's 8), and ``--set`` still wins over it.  The resolved spec a run
saves holds both the profile's name and every value it set, so a resumed or evaluated run is the same run.
Each entry names the paper's section it comes from; the table in docs/fidelity.md says why and what our
default does instead.
"""

from __future__ import annotations

from typing import Any

PROFILES: dict[str, dict[str, Any]] = {
    "lapp": {},  # our defaults: the task files as they are
    "paper": {
        # 4.3 / appendix: 6 masked self-attention layers, 128 dims, 8 heads, sinusoidal positions, and a
        # non-Markovian reward from an 8-step zero-padded window
        "preference": {"attention": "window", "layers": 6, "embed_dim": 128, "heads": 8,
                       # Algorithm 2: relabel and refit, then continue PPO with the new predictor
                       "background": False,
                       # Algorithm 2 / 4.3: 500 initial pairs, 1 pair per iteration labelled every 100
                       # iterations, members trained for 30 to 90 epochs
                       "initial_pairs": 500, "pairs_per_iteration": 1, "relabel_interval": 100,
                       "n_min": 30, "n_max": 90, "ensemble_size": 9, "keep": 3},
        # 4.2: the LLM itself decides which criteria matter at the robot's stage (adaptive criteria)
        "prompt": {"criteria": "adaptive"},
        # the appendix reward code: penalised contacts above 0.13 N; foot contact = vertical force > 1 N
        "sim": {"contact": {"collision_force": 0.13, "foot_contact": "vertical"}},
        # Isaac Gym / legged_gym envs multiply every reward scale by the policy step (our default too);
        # rsl_rl's actor and critic of the paper's runs
        "ppo": {"scale_by_dt": True, "actor_hidden": [512, 256, 128], "critic_hidden": [512, 256, 128]},
    },
}


def profile_layer(name: str) -> dict[str, Any]:
    """The table a profile lays over the task files (``KeyError`` naming the known profiles)."""
    try:
        return PROFILES[name]
    except KeyError:
        raise KeyError(f"unknown profile {name!r}; known: {', '.join(PROFILES)}") from None


def flat(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: a profile as the dotted keys it sets."""
    out: dict[str, Any] = {}
    for key, value in table.items():
        if isinstance(value, dict):
            out |= flat(value, f"{prefix}{key}.")
        else:
            out[f"{prefix}{key}"] = value
    return out

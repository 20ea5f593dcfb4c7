"""Env-reward terms: ``name -> fn(state, **params) -> Tensor[num_envs]``, composed by weight from ``[reward]``.

Terms use tensor methods only, so importing this package (to validate a TOML) never imports torch.
Installed packages add terms through the ``lapp.reward_terms`` entry-point group (see ``lapp_cli.plugins``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from lapp_cli.registry import close_match
from lapp_cli.rewards import manipulation as _manipulation  # noqa: F401 (registers the hands' terms)
from lapp_cli.rewards import terms as _terms  # noqa: F401 (registers the terms)
from lapp_cli.rewards.registry import REWARD_TERMS
from lapp_cli.spec.errors import SpecProblem
from lapp_cli.state import reads_problems

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec
    from lapp_cli.state import Family

REWARD_TERMS.accept_plugins("lapp.reward_terms")


def problems(spec: TaskSpec, family: Family | None) -> list[SpecProblem]:
    """The ``[reward]`` terms: known, their parameters, and what they read there in the robot's family."""
    out: list[SpecProblem] = []
    for name, term in spec.reward.items():
        if name not in REWARD_TERMS:
            out.append(SpecProblem(("reward", name), f"unknown reward term{close_match(name, REWARD_TERMS)}"))
            continue
        entry = REWARD_TERMS.get(name)
        try:
            entry.resolve_params(term.params)
        except ValueError as exc:
            out.append(SpecProblem(("reward", name), str(exc)))
        out += reads_problems(("reward", name), f"reward term {name!r}", entry.requires, family, spec)
    return out


__all__ = ["REWARD_TERMS", "problems"]

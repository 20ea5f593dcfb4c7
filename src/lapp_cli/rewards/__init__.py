"""Env-reward terms: ``name -> fn(state, **params) -> Tensor[num_envs]``, composed by weight from ``[reward]``.

Terms use tensor methods only, so importing this package (to validate a TOML) never imports torch.
"""

from lapp_cli.rewards import terms as _terms  # noqa: F401 (registers the terms)
from lapp_cli.rewards.registry import REWARD_TERMS

__all__ = ["REWARD_TERMS"]

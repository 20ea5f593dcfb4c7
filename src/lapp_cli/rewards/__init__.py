"""Env-reward terms: ``name -> fn(state, **params) -> Tensor[num_envs]``, composed by weight from ``[reward]``.

Terms use tensor methods only, so importing this package (to validate a TOML) never imports torch.
Installed packages add terms through the ``lapp.reward_terms`` entry-point group (see ``lapp_cli.plugins``).
"""

from lapp_cli.rewards import manipulation as _manipulation  # noqa: F401 (registers the hands' terms)
from lapp_cli.rewards import terms as _terms  # noqa: F401 (registers the terms)
from lapp_cli.rewards.registry import REWARD_TERMS

REWARD_TERMS.accept_plugins("lapp.reward_terms")

__all__ = ["REWARD_TERMS"]

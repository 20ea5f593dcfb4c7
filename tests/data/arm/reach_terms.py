"""The reach family's own metric and reward term: a task-local plug-in (reach.toml names it)."""

import numpy as np

from lapp_cli.metrics import METRICS
from lapp_cli.rewards import REWARD_TERMS


@METRICS.register(requires=("tip_to_goal",))
def goal_distance(seg, dt):
    """Mean distance from the fingertip to the goal over the segment, m."""
    return np.linalg.norm(np.asarray(seg["tip_to_goal"]), axis=-1).mean(axis=1)


@REWARD_TERMS.register(requires=("tip_to_goal",))
def goal_distance_term(state):
    """Distance from the fingertip to the goal, m (use a negative weight)."""
    return state["tip_to_goal"].norm(dim=1)

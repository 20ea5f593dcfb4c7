"""Segment and episode metrics: ``name -> fn(segment, dt, **params) -> ndarray[batch]``.

``segment[name]`` is a numpy array (batch, T, *shape) of one state variable over T policy steps.
The scripted teacher's criteria and ``lapp eval`` both use this one registry: one definition each.
"""

from lapp_cli.metrics import library as _library  # noqa: F401  (registers the metrics)
from lapp_cli.metrics.registry import METRICS

__all__ = ["METRICS"]

"""Segment and episode metrics: ``name -> fn(segment, dt, **params) -> ndarray[batch]``.

``segment[name]`` is a numpy array (batch, T, *shape) of one state variable over T policy steps.
The scripted teacher's criteria and ``lapp eval`` both use this one registry: one definition each.
Installed packages add metrics through the ``lapp.metrics`` entry-point group (see ``lapp_cli.plugins``).
"""

from lapp_cli.metrics import library as _library  # noqa: F401  (registers the metrics)
from lapp_cli.metrics import manipulation as _manipulation  # noqa: F401  (the hands tasks' metrics)
from lapp_cli.metrics.registry import METRICS

METRICS.accept_plugins("lapp.metrics")

__all__ = ["METRICS"]

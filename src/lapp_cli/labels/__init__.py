"""Labelling: reply parsing, majority vote, and the labellers behind one interface.

``make_labeller(spec)`` picks the labeller named by ``llm.labeller``: ``scripted`` (offline, the
default), ``replay:<labelled pairs file>``, or any litellm model string.  Each has
``label(pairs, context) -> LabelBatch``.  litellm is imported only when an LLM labeller is built.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from lapp_cli.labels.base import LabelBatch, LabelContext, LabelCounts, Labeller, LabellerError
from lapp_cli.labels.parse import ReplyError, parse_reply
from lapp_cli.labels.vote import LABEL_TO_Y, majority, to_y

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec

REPLAY_PREFIX = "replay:"


def is_llm(labeller: str) -> bool:
    return labeller != "scripted" and not labeller.startswith(REPLAY_PREFIX)


def make_labeller(spec: TaskSpec, spent_usd: float = 0.0) -> Labeller:
    """The configured labeller. ``spent_usd`` carries the budget already used by a resumed run."""
    name = spec.llm.labeller
    if name == "scripted":
        from lapp_cli.labels.scripted import ScriptedLabeller

        return ScriptedLabeller(spec)
    if name.startswith(REPLAY_PREFIX):
        from lapp_cli.labels.replay import ReplayLabeller
        from lapp_cli.spec.loader import find_file

        target = name[len(REPLAY_PREFIX):]
        source = getattr(spec, "_source", None)
        found = find_file(target, Path(source)) if source else None
        return ReplayLabeller(found or target)
    from lapp_cli.labels.llm import LitellmLabeller
    from lapp_cli.spec.loader import check_sendable

    check_sendable(spec)  # a resumed run's api_base lost its credentials to redaction: ask, never send it
    return LitellmLabeller(spec, spent_usd=spent_usd)


__all__ = ["LABEL_TO_Y", "LabelBatch", "LabelContext", "LabelCounts", "Labeller", "LabellerError", "ReplyError",
           "is_llm", "majority", "make_labeller", "parse_reply", "to_y"]

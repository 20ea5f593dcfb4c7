"""Labelling: reply parsing, majority vote, and the labellers behind one interface.

``make_labeller(spec)`` picks the labeller named by ``llm.labeller``: a name in ``LABELLERS`` --
``scripted`` (offline, the default), ``replay:<labelled pairs file>``, or one an installed package adds
through the ``lapp.labellers`` entry-point group (``NAME`` or ``NAME:ARG``) -- or else any litellm model
string.  Each has ``label(pairs, context) -> LabelBatch``.  litellm is imported only when an LLM labeller
is built.

A ``LABELLERS`` entry is a factory ``fn(spec, arg) -> Labeller``; ``arg`` is the text after ``NAME:``
("" without one).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from lapp_cli.labels.base import LabelBatch, LabelContext, LabelCounts, Labeller, LabellerError
from lapp_cli.labels.llm import LitellmLabeller, read_api_key
from lapp_cli.labels.parse import ReplyError, parse_reply
from lapp_cli.labels.replay import ReplayLabeller
from lapp_cli.labels.scripted import ScriptedLabeller
from lapp_cli.labels.vote import LABEL_TO_Y, majority, to_y
from lapp_cli.prompts import import_litellm
from lapp_cli.registry import Entry, Registry, close_match
from lapp_cli.spec.errors import SpecProblem
from lapp_cli.spec.loader import find_file
from lapp_cli.spec.secrets import check_sendable, looks_secret

if TYPE_CHECKING:
    from lapp_cli.spec.models import TaskSpec

REPLAY_PREFIX = "replay:"
LABELLERS = Registry("labeller")


@LABELLERS.register()
def scripted(spec: TaskSpec, arg: str) -> Labeller:
    """The offline scripted teacher: ranks each pair by the task's [teacher] criteria."""
    return ScriptedLabeller(spec)


@LABELLERS.register()
def replay(spec: TaskSpec, arg: str) -> Labeller:
    """replay:FILE: the labels of a labelled pairs file, matched by pair id."""
    source = spec.source_file
    found = find_file(arg, Path(source)) if source else None
    return ReplayLabeller(found or arg)


LABELLERS.accept_plugins("lapp.labellers")


def labeller_entry(labeller: str) -> tuple[Entry, str] | None:
    """The ``LABELLERS`` entry and argument ``labeller`` names (``NAME`` or ``NAME:ARG``), or None for an LLM."""
    name, _, arg = labeller.partition(":")
    return (LABELLERS.get(name), arg) if name in LABELLERS else None


def is_llm(labeller: str) -> bool:
    return labeller_entry(labeller) is None


def problems(spec: TaskSpec) -> list[SpecProblem]:
    """Why litellm could not route ``llm.labeller`` (resolved offline, exactly as a request would).
    litellm is imported only for an LLM labeller, so validating a scripted task stays fast."""
    name = spec.llm.labeller
    if not is_llm(name):
        return []
    litellm = import_litellm()
    provider = spec.llm.extra.get("custom_llm_provider")
    try:
        litellm.get_llm_provider(name, custom_llm_provider=provider if isinstance(provider, str) else None,
                                 api_base=spec.llm.api_base)
    except Exception:  # litellm raises BadRequestError("LLM Provider NOT provided"); any failure here is fatal later
        prefix = name.split("/", 1)[0] if "/" in name else ""
        known = [getattr(p, "value", str(p)) for p in litellm.provider_list]
        hint = close_match(prefix, known) if prefix else ""
        shown = "" if looks_secret(name) else f" {name!r}"
        return [SpecProblem(("llm", "labeller"), f"litellm cannot tell which provider serves{shown}{hint}; write "
                            "PROVIDER/MODEL (e.g. openai/gpt-4o-mini, anthropic/claude-3-5-haiku-latest, "
                            "ollama/llama3.1; an OpenAI-compatible server at llm.api_base: openai/MODEL), "
                            "'scripted' or 'replay:FILE'")]
    return []


def make_labeller(spec: TaskSpec, spent_usd: float = 0.0) -> Labeller:
    """The configured labeller. ``spent_usd`` carries the budget already used by a resumed run."""
    found = labeller_entry(spec.llm.labeller)
    if found is not None:
        entry, arg = found
        return entry.fn(spec, arg)
    check_sendable(spec)  # a resumed run's api_base lost its credentials to redaction: ask, never send it
    read_api_key(spec.llm)  # a missing key is known before the cache folder is made or a pair is rendered
    return LitellmLabeller(spec, spent_usd=spent_usd)


__all__ = ["LABELLERS", "LABEL_TO_Y", "LabelBatch", "LabelContext", "LabelCounts", "Labeller", "LabellerError",
           "ReplyError", "is_llm", "labeller_entry", "majority", "make_labeller", "parse_reply", "to_y"]

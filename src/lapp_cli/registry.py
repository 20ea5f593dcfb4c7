"""A tiny name -> function registry with declared parameters, shared by reward terms, metrics, labellers and
pair selectors.

Entries declare their parameters (with defaults) and the state variables they read, so a task TOML can be
validated against the registry without running anything — and without importing torch.

A registry that ``accept_plugins(group)`` also holds what installed packages declare there (see
``lapp_cli.plugins``).  Those are imported lazily: only when a name is not among the built-ins, or when the
registry is listed.  A name defined twice is an error naming both definitions.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

_loading: list[str] = []  # what is being imported right now (a plug-in file or an entry point), innermost last


class DuplicateName(ValueError):
    """A name is registered twice; the message names the definition that was there first."""


@dataclass(frozen=True)
class Entry:
    name: str
    fn: Callable[..., Any]
    params: dict[str, Any]
    requires: tuple[str, ...]
    doc: str
    extra: dict[str, Any] = field(default_factory=dict)
    source: str = "lapp"  # "lapp (module)" for a built-in, else the plug-in that defined it
    unit: str = ""  # of the value (a metric's: what tables' headers and plots' axes say); "" = none declared

    def resolve_params(self, given: dict[str, Any]) -> dict[str, Any]:
        """Defaults overlaid with ``given``; raises ``ValueError`` naming an unknown parameter."""
        unknown = [k for k in given if k not in self.params]
        if unknown:
            hint = close_match(unknown[0], self.params)
            known = ", ".join(sorted(self.params)) or "none"
            raise ValueError(f"{self.name!r} has no parameter {unknown[0]!r}{hint} (parameters: {known})")
        return {**self.params, **given}


class Registry:
    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.group: str | None = None  # entry-point group of plug-ins, e.g. "lapp.metrics"
        self._entries: dict[str, Entry] = {}
        self._plugins_loaded = True

    def register(self, name: str | None = None, *, requires: tuple[str, ...] = (), unit: str = "", **params: Any
                 ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
            key = name or fn.__name__
            if key in self._entries:
                raise DuplicateName(f"{self.kind} {key!r} is already defined by {self._entries[key].source}")
            doc = " ".join((fn.__doc__ or "").split())
            source = _loading[-1] if _loading else f"lapp ({fn.__module__})"
            self._entries[key] = Entry(key, fn, dict(params), tuple(requires), doc, source=source, unit=unit)
            return fn

        return wrap

    def accept_plugins(self, group: str) -> None:
        """Let installed packages add entries through entry-point ``group`` (call after the built-ins)."""
        self.group, self._plugins_loaded = group, False

    def load_plugins(self) -> None:
        """Import the installed plug-ins of this registry's group, once."""
        if not self._plugins_loaded:
            self._plugins_loaded = True
            from lapp_cli.plugins import load_entry_points  # why: plugins imports this module (a cycle)

            load_entry_points(self)

    def _find(self, name: str) -> Entry | None:
        if name not in self._entries:
            self.load_plugins()
        return self._entries.get(name)

    def get(self, name: str) -> Entry:
        entry = self._find(name)
        if entry is None:
            raise KeyError(f"unknown {self.kind} {name!r}{close_match(name, self)}")
        return entry

    def __contains__(self, name: object) -> bool:
        return isinstance(name, str) and self._find(name) is not None

    def __iter__(self) -> Iterator[str]:
        self.load_plugins()
        return iter(sorted(self._entries))

    def __len__(self) -> int:
        self.load_plugins()
        return len(self._entries)

    def items(self) -> list[tuple[str, Entry]]:
        self.load_plugins()
        return sorted(self._entries.items())


def close_match(word: str, candidates: Any) -> str:
    """A '; did you mean X?' suffix, or '' when nothing is close."""
    found = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {found[0]!r}?)" if found else ""

"""A tiny name -> function registry with declared parameters, shared by reward terms and metrics.

Entries declare their parameters (with defaults) and the state variables they read, so a task TOML can be
validated against the registry without running anything — and without importing torch.
"""

from __future__ import annotations

import difflib
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any


@dataclass(frozen=True)
class Entry:
    name: str
    fn: Callable[..., Any]
    params: dict[str, Any]
    requires: tuple[str, ...]
    doc: str
    extra: dict[str, Any] = field(default_factory=dict)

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
        self._entries: dict[str, Entry] = {}

    def register(self, name: str | None = None, *, requires: tuple[str, ...] = (), **params: Any
                 ) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
        def wrap(fn: Callable[..., Any]) -> Callable[..., Any]:
            key = name or fn.__name__
            if key in self._entries:
                raise ValueError(f"{self.kind} {key!r} registered twice")
            doc = " ".join((fn.__doc__ or "").split())
            self._entries[key] = Entry(key, fn, dict(params), tuple(requires), doc)
            return fn

        return wrap

    def get(self, name: str) -> Entry:
        try:
            return self._entries[name]
        except KeyError:
            raise KeyError(f"unknown {self.kind} {name!r}{close_match(name, self._entries)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(sorted(self._entries))

    def __len__(self) -> int:
        return len(self._entries)

    def items(self) -> list[tuple[str, Entry]]:
        return sorted(self._entries.items())


def close_match(word: str, candidates: Any) -> str:
    """A '; did you mean X?' suffix, or '' when nothing is close."""
    found = difflib.get_close_matches(word, list(candidates), n=1, cutoff=0.6)
    return f" (did you mean {found[0]!r}?)" if found else ""

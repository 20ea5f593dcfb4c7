from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

OVERRIDES = "--set"  # the layer name of ``--set KEY=VALUE`` overrides in errors (spec.loader)

# Control characters (a key written "a\nb" in TOML, a stray byte) would break the one-line-per-problem rule.
_CONTROL = re.compile(r"[\x00-\x08\x0a-\x1f\x7f]")


def _one_line(text: str) -> str:
    return _CONTROL.sub(lambda m: ascii(m.group(0))[1:-1], text)


class SpecError(Exception):
    """Bad input (a task file, a flag, a run folder's file): names the file, the dotted key and what was
    expected.  The CLI prints one line per problem and exits 2.

    Several problems found in one pass travel together: ``SpecError.many(errors)``; ``problems`` lists them
    (a single error lists itself)."""

    def __init__(self, file: str | Path | None, key: str | None, message: str) -> None:
        self.file = str(file) if file is not None else None
        self.key = key
        self.message = message
        self.problems: list[SpecError] = [self]
        where = ": ".join(part for part in (self.file, key) if part)
        super().__init__(_one_line(f"{where}: {message}" if where else message))

    @classmethod
    def many(cls, errors: Sequence[SpecError]) -> SpecError:
        """One error carrying every problem of ``errors`` (flattened, in order); str() has one per line."""
        flat = [p for e in errors for p in e.problems]
        if len(flat) == 1:
            return flat[0]
        first = flat[0]
        combined = cls(first.file, first.key, first.message)
        combined.problems = flat
        combined.args = ("\n".join(str(p) for p in flat),)
        return combined

    def lines(self) -> list[str]:
        return [str(p) for p in self.problems]

    def naming_flags(self, flags: Mapping[str, str]) -> SpecError:
        """This error with every problem about a key that a command-line flag set (``flags``: dotted key ->
        flag, e.g. ``{"sim.num_envs": "--num-envs"}``) put on that flag instead of on ``--set`` or on nothing:
        the user typed the flag, not the key.  ``flags`` holds only the keys whose final value a flag gave
        (a later ``--set`` of the same key wins, and is then blamed itself)."""
        # the flag gave the key its final value, so a problem with that key is the flag's, wherever it was found
        renamed = [SpecError(flags[p.key], p.key, p.message) if p.key in flags else p for p in self.problems]
        if all(new is old for new, old in zip(renamed, self.problems, strict=True)):
            return self
        return SpecError.many(renamed)


@dataclass(frozen=True)
class SpecProblem:
    """One problem the owner of a name (a registry, the prompt templates, a robot family, a backend) finds in
    a loaded spec: ``loc`` is the key's place in the task's tables, e.g. ``("sim", "robot")``; the validator
    names the file that holds it.  ``file``: a problem of another file (a template's line), reported as is."""

    loc: tuple[Any, ...]
    message: str
    file: str | None = None


def error_line(message: str, console: object | None = None) -> None:
    """Print ``error: message`` as plain text (never rich markup: messages hold paths such as "runs[/b]"),
    on ``console`` or else on stderr."""
    from rich.console import Console
    from rich.text import Text

    out = console if isinstance(console, Console) else Console(stderr=True, highlight=False)
    out.print(Text("error", style="red") + Text(f": {message}"), soft_wrap=True)


def note_line(message: str) -> None:
    """Print ``note: message`` as plain text on stderr: what a command chose for the user and why (stdout
    stays the command's output, e.g. ``--json``)."""
    from rich.console import Console
    from rich.text import Text

    Console(stderr=True, highlight=False).print(Text("note", style="yellow") + Text(f": {message}"), soft_wrap=True)

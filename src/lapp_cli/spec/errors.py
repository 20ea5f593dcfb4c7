from __future__ import annotations

from pathlib import Path


class SpecError(Exception):
    """A problem with a task file: names the file, the dotted key and what was expected."""

    def __init__(self, file: str | Path | None, key: str | None, message: str) -> None:
        self.file = str(file) if file is not None else None
        self.key = key
        self.message = message
        where = ": ".join(part for part in (self.file, key) if part)
        super().__init__(f"{where}: {message}" if where else message)

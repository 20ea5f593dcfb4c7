"""Atomic file writes: nothing a user paid for or waited for is left half-written by a crash."""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import BinaryIO

from lapp_cli.spec.errors import SpecError


def available_cores() -> int:
    """The cores this process may run on: its CPU affinity (taskset, a container's cpuset), not the machine's."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """Write through ``write(fileobj)`` to a temporary file in the same folder, fsync, then rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda fh: fh.write(text.encode("utf-8")))


# --- reading files other people wrote -----------------------------------------------------------------
# Run folders, caches and pairs files are shared between people: they are untrusted input.  Readers go
# through these so a damaged or crafted file is one clear error naming the file (exit 2), never a
# traceback, and never code run by unpickling.

def read_json(path: str | Path, what: str) -> dict:
    """A JSON object from ``path``; a missing, truncated, non-UTF-8 or non-object file is a SpecError."""
    import json

    path = Path(path)
    try:
        value = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpecError(path, None, f"{what} is missing") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise SpecError(path, None, f"cannot read {what}: damaged or not JSON ({type(exc).__name__})") from None
    if not isinstance(value, dict):
        raise SpecError(path, None, f"cannot read {what}: expected a JSON object")
    return value


def load_tensors(path: str | Path, what: str, map_location: str = "cpu") -> dict:
    """A torch file holding only tensors and plain data (``weights_only=True``: nothing in it can run code).

    Anything else (a truncated file, garbage, a pickle that asks for arbitrary objects) is one SpecError."""
    import pickle
    import zipfile

    import torch

    path = Path(path)
    if not path.is_file():
        raise SpecError(path, None, f"{what} is missing")
    try:
        value = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError:
        raise SpecError(path, None, f"refusing to load {what}: it holds objects other than tensors and plain "
                        "data (a file that could run code when loaded)") from None
    except (OSError, RuntimeError, EOFError, ValueError, TypeError, KeyError, AttributeError, IndexError,
            UnicodeDecodeError, zipfile.BadZipFile, MemoryError, OverflowError) as exc:
        raise SpecError(path, None, f"cannot read {what}: truncated, damaged or not a torch file "
                        f"({type(exc).__name__})") from None
    if not isinstance(value, dict):
        raise SpecError(path, None, f"cannot read {what}: expected a dictionary of tensors")
    return value


def check_writable(path: str | Path, key: str, directory: bool = False) -> Path:
    """Fail early (before rendering, labelling or training) when ``path`` cannot be written.

    ``directory``: ``path`` is a folder to create or fill; else a file whose parent folder is created."""
    path = Path(path).expanduser()
    folder = path if directory else path.parent
    if not directory and path.is_dir():
        raise SpecError(path, key, "is a folder; expected a file path")
    if directory and path.exists() and not path.is_dir():
        raise SpecError(path, key, "is a file; expected a folder")
    existing = folder
    while not existing.exists():  # the nearest folder that exists must let us create the rest
        existing = existing.parent
    if not existing.is_dir():
        raise SpecError(path, key, f"cannot create it: {existing} is a file")
    if not os.access(existing, os.W_OK | os.X_OK) or (path.exists() and not os.access(path, os.W_OK)):
        raise SpecError(path, key, "not writable (permission denied)")
    return path

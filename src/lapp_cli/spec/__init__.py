"""Task specs: pydantic models of the task TOML, ``extends`` merging, ``--set`` overrides, errors, and the
schema (every key with its type, default and description: ``lapp tasks schema``).

Names load lazily so that ``lapp --help`` (which only needs ``SpecError``) never builds the models.
"""

from __future__ import annotations

import importlib
from typing import Any

from lapp_cli.spec.errors import SpecError

_EXPORTS = {"TaskSpec": "models", "dumps_toml": "loader", "find_file": "loader",
            "resolved_dict": "loader", "schema_rows": "models"}

__all__ = ["SpecError", *sorted(_EXPORTS)]


def __getattr__(name: str) -> Any:
    if name not in _EXPORTS:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)

"""Task specs: pydantic models of the task TOML, ``extends`` merging, ``--set`` overrides, errors."""

from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.loader import dumps_toml, find_file, load_task, resolved_dict
from lapp_cli.spec.models import TaskSpec

__all__ = ["SpecError", "TaskSpec", "dumps_toml", "find_file", "load_task", "resolved_dict"]

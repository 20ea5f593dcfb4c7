"""What the CLI's commands run, in one module that ``cli`` imports on the first command that needs it: so
``lapp --help`` builds no pydantic model and imports no numpy, and ``cli`` names no module lazily but this one.
Torch and the simulators load later still, inside the commands that step one."""

from lapp_cli.evaluation.commands import run_compare, run_eval, run_export, run_play, run_plot
from lapp_cli.labels import LabellerError
from lapp_cli.labels.commands import LabellingFailed, rollout_pairs, run_label, run_label_dry_run
from lapp_cli.predictor.fit_command import run_fit
from lapp_cli.spec.loader import dumps_toml, load_raw
from lapp_cli.spec.models import schema_rows
from lapp_cli.sweep.commands import run_report, run_sweep
from lapp_cli.training.run import run_training
from lapp_cli.validate import load_task
from lapp_cli.zoo.add import add_entry
from lapp_cli.zoo.entries import Entry, find_entries, find_entry, read_card

__all__ = ["Entry", "LabellerError", "LabellingFailed", "add_entry", "dumps_toml", "find_entries", "find_entry",
           "load_raw", "load_task", "read_card", "rollout_pairs", "run_compare", "run_eval", "run_export", "run_fit",
           "run_label", "run_label_dry_run", "run_play", "run_plot", "run_report", "run_sweep", "run_training",
           "schema_rows"]

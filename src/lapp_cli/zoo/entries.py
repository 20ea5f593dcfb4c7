"""Finding, reading and checking zoo entries, and ``ZooRun``: what an entry is to the rest of lapp.

Entry names are looked up as task names are: ``$LAPP_ZOO_DIR``, ``./zoo`` (local), then the shipped zoo;
the first folder holding ``NAME/card.toml`` wins.  Every use of an entry hashes the files its card lists
(no torch needed) and refuses a mismatch, a missing file or a file the card does not list; the policy's
network shapes are checked against the entry's spec before the policy is loaded.
"""

from __future__ import annotations

import difflib
import hashlib
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from lapp_cli.io import load_tensors
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import Bound, Strict
from lapp_cli.tasks import Found, find_named, lookup_sources
from lapp_cli.training.init_from import describe_layout, layout_sizes
from lapp_cli.training.rundir import RunDir
from lapp_cli.validate import load_task
from lapp_cli.zoo import PREFIX

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

CARD = "card.toml"
NAME = re.compile(r"[a-z0-9][a-z0-9_-]{0,63}")
OUTPUT_ROOT = Path("runs") / "zoo"  # videos, plots and exports of an entry: never inside the (shipped) entry
_MLP_WEIGHT = re.compile(r"mlp\.(\d+)\.weight")


# --- the card -----------------------------------------------------------------------------------------

class MetricSummary(Strict):
    mean: float
    std: float
    min: float
    max: float
    unit: str


class Training(Strict):
    command: str
    seed: int
    num_envs: int
    iterations: int
    env_steps: int
    wall_clock_s: float | None = None  # None: the run has no TensorBoard events to time it by
    machine: str
    device: str
    preference: bool
    labeller: str | None = None


class PolicyInfo(Strict):
    file: str
    checkpoint: int
    contents: str
    bytes: int
    observation_values: int
    actions: int
    actor_hidden: list[int]
    critic_observation_values: int
    critic_hidden: list[int]


class Evaluation(Strict):
    command: str
    file: str
    episodes: int
    randomize: bool
    command_m_s: float | None = None  # None: the task has no velocity command
    metrics: dict[str, MetricSummary]


class Claim(Strict):
    summary: str
    metric: str
    episodes: int
    command_m_s: float | None = None
    bounds: dict[str, Bound]


class Card(Strict):
    name: str
    description: str
    task: str
    robot: str
    spec: str
    lapp_version: str
    created: str
    training: Training
    policy: PolicyInfo
    eval: Evaluation
    claim: Claim
    files: dict[str, str]


def read_card(path: Path) -> Card:
    """The card at ``path``; unreadable TOML or a wrong field is a SpecError naming the card and the key."""
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpecError(path, None, "the zoo card is missing") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SpecError(path, None, f"cannot read the zoo card: {exc}") from None
    try:
        return Card.model_validate(data)
    except ValidationError as exc:
        raise SpecError.many([SpecError(path, ".".join(str(p) for p in err["loc"]) or None, err["msg"])
                              for err in exc.errors()]) from None


def claim_failures(claim: Claim, result: dict[str, Any]) -> list[str]:
    """Each bound of ``claim`` that the ``lapp eval --json`` object ``result`` does not meet, in words."""
    metrics = result["metrics"]
    out = []
    for label, bound in claim.bounds.items():
        if label not in metrics:
            out.append(f"{label} was not evaluated (have: {', '.join(metrics)})")
            continue
        value = metrics[label]["mean"]
        if not bound.holds(value):
            out.append(f"{label} is {value:.4g}, the claim says {bound_text(bound)}")
    return out


def bound_text(bound: Bound) -> str:
    parts = ([f">= {bound.min:g}"] if bound.min is not None else []) + \
            ([f"<= {bound.max:g}"] if bound.max is not None else [])
    return " and ".join(parts)


# --- finding entries ------------------------------------------------------------------------------------

def zoo_sources() -> list[tuple[str, Path]]:
    """The zoo folders that exist, in lookup order, each with where it comes from (as ``task_sources``)."""
    return lookup_sources("LAPP_ZOO_DIR", "zoo")


EntryRef = Found  # an entry name, its folder, where it was found, and the sources of entries it hides


def find_entries() -> dict[str, Found]:
    """Every entry name in the zoo folders and the folder it resolves to, sorted by name."""
    return find_named(zoo_sources(), lambda folder: (
        (p.name, p) for p in sorted(folder.iterdir()) if not p.name.startswith(".") and (p / CARD).is_file()))


def find_entry(name: str) -> Entry:
    """The entry called ``name`` (``zoo:`` may lead it), card read; unknown names get a suggestion."""
    name = name.removeprefix(PREFIX)
    entries = find_entries()
    if name not in entries:
        close = difflib.get_close_matches(name, list(entries), n=1, cutoff=0.5)
        hint = f"did you mean {PREFIX}{close[0]}? " if close else ""
        known = ", ".join(entries) or "none found"
        raise SpecError(f"{PREFIX}{name}", None, f"no such zoo entry; {hint}(entries: {known}; see lapp zoo list)")
    ref = entries[name]
    return Entry(ref.name, ref.path, ref.source, read_card(ref.path / CARD))


def find_run(name: str) -> ZooRun:
    """``zoo:NAME`` as a run: the entry found, its files checked against its card."""
    entry = find_entry(name)
    entry.verify()
    return ZooRun(entry)


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _safe(rel: str) -> bool:
    parts = Path(rel).parts
    return bool(parts) and not Path(rel).is_absolute() and ".." not in parts


@dataclass
class Entry:
    name: str
    path: Path
    source: str
    card: Card

    @property
    def card_file(self) -> Path:
        return self.path / CARD

    @property
    def spec_file(self) -> Path:
        return self.path / self.card.spec

    @property
    def policy_file(self) -> Path:
        return self.path / self.card.policy.file

    def required(self) -> list[str]:
        """What every entry holds, so the card must hash it: the spec, the policy, its meta.json, ``latest``."""
        policy = Path(self.card.policy.file)
        return [self.card.spec, policy.as_posix(), (policy.parent / "meta.json").as_posix(), "latest"]

    def verify(self) -> None:
        """SpecError unless the card fits its folder and every file of the entry is one the card hashes,
        with that hash: a file changed after ``lapp zoo add`` wrote the card is refused, naming the file."""
        card, where = self.card, self.card_file
        if card.name != self.name:
            raise SpecError(where, "name", f"is {card.name!r}, but the entry's folder is {self.name!r}")
        expected = f"checkpoints/{card.policy.checkpoint:06d}/policy.pt"
        if Path(card.policy.file).as_posix() != expected:
            raise SpecError(where, "policy.file", f"expected {expected!r} (policy.checkpoint is "
                            f"{card.policy.checkpoint})")
        for rel in card.files:
            if not _safe(rel):
                raise SpecError(where, "files", f"{rel!r} is not a path inside the entry")
        listed = {Path(rel).as_posix(): digest for rel, digest in card.files.items()}
        for rel in self.required():
            if rel not in listed:
                raise SpecError(where, "files", f"does not list {rel}, which every entry has")
        for rel, digest in listed.items():
            file = self.path / rel
            if not file.is_file():
                raise SpecError(file, None, f"is missing (the zoo card {where} lists it)")
            actual = sha256(file)
            if actual != digest.lower():
                raise SpecError(file, None, f"sha256 {actual[:16]}... does not match the {digest[:16]}... that "
                                f"{where} gives: the file changed after lapp zoo add wrote the card; refusing "
                                "to load it")
        for file in sorted(self.path.rglob("*")):
            rel = file.relative_to(self.path)
            if any(part.startswith(".") or part == "__pycache__" for part in rel.parts) or not file.is_file():
                continue
            if rel.as_posix() != CARD and rel.as_posix() not in listed:
                raise SpecError(file, None, f"is not listed in {where}: an entry holds only the files its card "
                                "hashes")


# --- the policy's networks against the spec -------------------------------------------------------------

def _mlp_shapes(state: Any, file: Path, key: str) -> tuple[int, list[int], int]:
    """(inputs, hidden widths, outputs) of an rsl_rl MLP state dict."""
    if not isinstance(state, dict):
        raise SpecError(file, None, f"not an rsl_rl policy checkpoint (no {key!r})")
    layers = sorted((int(m.group(1)), tuple(v.shape)) for k, v in state.items()
                    if (m := _MLP_WEIGHT.fullmatch(k)) and hasattr(v, "shape") and len(v.shape) == 2)
    if not layers:
        raise SpecError(file, None, f"not an rsl_rl policy checkpoint ({key} has no mlp.N.weight)")
    outs = [shape[0] for _, shape in layers]
    return layers[0][1][1], outs[:-1], outs[-1]


def network_shapes(saved: dict, file: Path) -> dict[str, Any]:
    """The actor's and critic's shapes in a policy file (what a card records and the fit check compares)."""
    a_in, a_hidden, a_out = _mlp_shapes(saved.get("actor_state_dict"), file, "actor_state_dict")
    c_in, c_hidden, _ = _mlp_shapes(saved.get("critic_state_dict"), file, "critic_state_dict")
    return {"observation_values": a_in, "actor_hidden": a_hidden, "actions": a_out,
            "critic_observation_values": c_in, "critic_hidden": c_hidden}


def check_policy_fits(saved: dict, file: Path, spec: Any, spec_file: Path) -> dict[str, Any]:
    """SpecError naming both layouts when the networks in ``saved`` are not the ones ``spec`` builds (an
    entry's policy and spec that do not belong together); returns the shapes."""
    got = network_shapes(saved, file)
    obs, critic_obs, actions = layout_sizes(spec)
    want = {"observation_values": obs, "actor_hidden": list(spec.ppo.actor_hidden), "actions": actions,
            "critic_observation_values": critic_obs, "critic_hidden": list(spec.ppo.critic_hidden)}
    if got != want:
        raise SpecError(file, None, f"does not fit {spec_file}: the policy's actor takes "
                        f"{got['observation_values']} observation values through hidden layers "
                        f"{got['actor_hidden']} to {got['actions']} actions (critic: "
                        f"{got['critic_observation_values']} values, {got['critic_hidden']}); the spec lays out "
                        f"{describe_layout(spec, critic=True)}")
    return got


# --- an entry as a run ------------------------------------------------------------------------------------

class ZooRun(RunDir):
    """A zoo entry read as a run with one complete checkpoint: eval, play, export and --init-from take it
    unchanged.  It is never written: a resume or a checkpoint save is refused (the lock is where a writer
    starts), and outputs that default into the run folder go under ``runs/zoo/NAME`` instead."""

    def __init__(self, entry: Entry) -> None:
        super().__init__(entry.path)
        self.entry = entry
        self._fits = False

    @property
    def label(self) -> str:
        return f"{PREFIX}{self.entry.name}"

    @property
    def reference(self) -> str:
        return self.label

    @property
    def outputs(self) -> Path:
        return OUTPUT_ROOT / self.entry.name

    def lock(self, log: Any = print) -> Any:
        raise SpecError(self.label, None, "is a pretrained policy, not a run: it cannot be resumed or written; "
                        f"start a new run from it with lapp train TASK --init-from {self.label}")

    def select_checkpoint(self, which: str | int = "latest") -> tuple[Path, str | None]:
        path, note = super().select_checkpoint(which)
        if not self._fits:  # before any runner is built from the spec: both layouts named, not a size error
            file = path / "policy.pt"
            check_policy_fits(load_tensors(file, "policy checkpoint"), file,
                              load_task(self.spec_file, from_run=True), self.spec_file)
            self._fits = True
        return path, note

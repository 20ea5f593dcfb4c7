"""What a fit reports, and the two rules of paper Algorithm 1 as plain functions (no torch here)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any


def should_stop(epoch: int, train_loss: float, val_loss: float, n_min: int, alpha: float) -> bool:
    """Early stop after ``epoch`` (1-based, completed epochs): more than n_min epochs done and the
    validation loss above alpha times the training loss (the paper's ``n > N_min`` condition)."""
    return epoch > n_min and val_loss > alpha * train_loss


def stop_epoch(train_losses: Sequence[float], val_losses: Sequence[float], n_min: int, n_max: int,
               alpha: float) -> int:
    """Epoch count a member trains for, given its per-epoch losses: the first epoch the rule fires, else
    n_max.  The fit stops members with exactly this rule; tests replay recorded losses through it."""
    for epoch, (tr, va) in enumerate(zip(train_losses, val_losses, strict=False), start=1):
        if epoch >= n_max or should_stop(epoch, tr, va, n_min, alpha):
            return epoch
    raise ValueError(f"losses for {len(train_losses)} epochs end before the member stops (n_max {n_max})")


def select_members(val_losses: Sequence[float], keep: int) -> list[int]:
    """Indices of the ``keep`` members with the lowest final validation loss (ties: lower index first)."""
    if not 1 <= keep <= len(val_losses):
        raise ValueError(f"cannot keep {keep} of {len(val_losses)} members")
    return sorted(sorted(range(len(val_losses)), key=lambda i: (val_losses[i], i))[:keep])


@dataclass
class MemberReport:
    index: int
    epochs: int
    stopped_early: bool  # the alpha rule fired before n_max
    train_loss: float  # mean training loss of the last epoch (over its minibatches, before each update)
    val_loss: float  # validation loss after the last epoch: what selection ranks
    val_accuracy: float  # on validation pairs with a strict preference
    kept: bool = False
    train_history: list[float] = field(default_factory=list)
    val_history: list[float] = field(default_factory=list)


@dataclass
class FitReport:
    members: list[MemberReport]
    kept: list[int]
    n_train: int
    n_val: int
    val_accuracy: float  # the kept ensemble (mean reward) on the validation pairs with a strict preference
    seconds: float
    mode: str  # "batched" | "sequential"
    config: dict[str, Any] = field(default_factory=dict)

    def rows(self) -> list[dict[str, Any]]:
        """One flat row per member, for tables."""
        return [{"member": m.index, "epochs": m.epochs, "stop": "alpha" if m.stopped_early else "n_max",
                 "train_loss": m.train_loss, "val_loss": m.val_loss, "val_accuracy": m.val_accuracy,
                 "kept": m.kept} for m in self.members]

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> FitReport:
        members = [MemberReport(**m) for m in data["members"]]
        return cls(**{**data, "members": members})

"""Fit the reward ensemble on labelled segment pairs (paper Algorithm 1).

- Bradley–Terry over summed step rewards: P[σ1 ≻ σ0] = σ(R1 − R0); label noise P' = (1 − ε)P + ε/2;
  loss = cross-entropy of y ∈ {0, 0.5, 1} against P' (0.5: a tie is a soft target).
- One 9:1 train/validation split (``val_fraction``); M members from their own random init and their own
  minibatch order; Adam (``lr``, L2 ``weight_decay``), ``batch_size`` pairs per step, one epoch = one pass.
- After each epoch a member stops when ``report.should_stop`` fires (val > α·train after more than n_min
  epochs), else at n_max; its final weights and losses are its result.  Then ``report.select_members``
  keeps the ``keep`` lowest validation losses; the reward is their mean.

Members train stacked (``group_size`` members per batched matmul; stopped members leave the stack) or one
at a time (``group_size=1``).  Member i gets the same init and minibatch order either way, so the two
modes give the same ensemble up to float rounding.  Default: one at a time on a CPU, all stacked on a GPU.
Measured with 1 torch thread, 500 pairs x 24 steps, batch 256, seq_len 8 (``benchmarks/bench_predictor.py``):
paper size 11.1 s per member-epoch stacked vs 4.0 s one at a time (stacking 2.8x slower: a 256-pair batch
already fills the matmuls, and nine members' activations, ~6 GB, fall out of every cache); CPU preset
0.47 vs 0.55 s in one run, 0.46-0.62 vs 0.30-0.49 s in another (a wash within the noise of a shared CPU).
Stacking pays where per-call overhead dominates: tiny batches, or a GPU.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.predictor.networks import NetConfig, Params, init_params, step_rewards
from lapp_cli.predictor.report import FitReport, MemberReport, select_members, should_stop
from lapp_cli.predictor.reward import PreferenceReward

if TYPE_CHECKING:
    from lapp_cli.pairs import PairSet
    from lapp_cli.spec.models import ObservationSpec, PreferenceSpec, StateSpec
    from lapp_cli.state import StateVar

# on_epoch(member, epoch, train_loss, val_loss, val_accuracy, stopped); val_accuracy is NaN without a strict pair
EpochCallback = Callable[[int, int, float, float, float, bool], None]


def net_config(spec: PreferenceSpec, input_dim: int) -> NetConfig:
    return NetConfig(spec.predictor, input_dim, spec.seq_len, spec.layers, spec.embed_dim, spec.heads,
                     tuple(spec.mlp_hidden), spec.attention)


def preference_loss(returns: Tensor, labels: Tensor, epsilon: float) -> Tensor:
    """Mean noisy Bradley–Terry cross-entropy over the pair axis; returns (..., B, 2), labels (..., B)."""
    d = returns[..., 0] - returns[..., 1]
    log_eps = math.log(epsilon / 2) if epsilon > 0 else -math.inf
    log_keep = math.log1p(-epsilon)
    log_p0 = torch.logaddexp(F.logsigmoid(d) + log_keep, torch.full_like(d, log_eps))
    log_p1 = torch.logaddexp(F.logsigmoid(-d) + log_keep, torch.full_like(d, log_eps))
    return -((1 - labels) * log_p0 + labels * log_p1).mean(-1)


def preference_accuracy(returns: Tensor, labels: Tensor) -> Tensor:
    """Share of strictly preferred pairs (y = 0 or 1) whose preferred segment has the higher return."""
    strict = labels != 0.5
    right = ((returns[..., 1] > returns[..., 0]) == (labels > 0.5)) & strict
    n = strict.sum(-1)
    return torch.where(n > 0, right.sum(-1) / n.clamp(min=1), torch.full(n.shape, math.nan))


def split_pairs(n: int, val_fraction: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Random train/validation indices; at least one pair on each side."""
    if n < 2:
        raise ValueError(f"need at least 2 labelled pairs to fit, got {n}")
    n_val = min(n - 1, max(1, round(n * val_fraction)))
    order = np.random.default_rng(seed).permutation(n)
    return np.sort(order[n_val:]), np.sort(order[:n_val])


class StackedAdam:
    """Adam with L2 weight decay (as ``torch.optim.Adam``) on member-stacked tensors; members can leave."""

    def __init__(self, params: Params, lr: float, weight_decay: float, betas: tuple[float, float] = (0.9, 0.999),
                 eps: float = 1e-8) -> None:
        self.params, self.lr, self.wd, self.betas, self.eps = params, lr, weight_decay, betas, eps
        self.m = {k: torch.zeros_like(v) for k, v in params.items()}
        self.v = {k: torch.zeros_like(v) for k, v in params.items()}
        self.t = 0

    @torch.no_grad()
    def step(self) -> None:
        self.t += 1
        b1, b2 = self.betas
        c1, c2 = 1 - b1 ** self.t, 1 - b2 ** self.t
        for k, p in self.params.items():
            g = p.grad if self.wd == 0 else p.grad.add(p, alpha=self.wd)
            self.m[k].mul_(b1).add_(g, alpha=1 - b1)
            self.v[k].mul_(b2).addcmul_(g, g, value=1 - b2)
            p.addcdiv_(self.m[k], (self.v[k] / c2).sqrt_().add_(self.eps), value=-self.lr / c1)
            p.grad = None

    def keep(self, rows: list[int]) -> Params:
        """Drop every member not in ``rows`` (positions in the stack); returns the new parameters."""
        idx = torch.tensor(rows, device=next(iter(self.params.values())).device)
        self.params = {k: v.detach()[idx].requires_grad_(True) for k, v in self.params.items()}
        self.m = {k: v[idx] for k, v in self.m.items()}
        self.v = {k: v[idx] for k, v in self.v.items()}
        return self.params


def _returns(p: Params, cfg: NetConfig, x: Tensor) -> Tensor:
    """Segment returns (A, B, 2) of pairs x (A, B, 2, T, D)."""
    a, b, _, t, d = x.shape
    return step_rewards(p, cfg, x.reshape(a, 2 * b, t, d)).sum(-1).reshape(a, b, 2)


def _train_group(ids: list[int], cfg: NetConfig, spec: PreferenceSpec, data: dict[str, Tensor],
                 gens: list[torch.Generator], on_epoch: EpochCallback | None
                 ) -> dict[int, tuple[Params, MemberReport]]:
    """Train members ``ids`` stacked; each stops by the rule on its own and leaves the stack."""
    device = data["x_tr"].device
    params = {k: v.to(device).requires_grad_(True) for k, v in init_params(cfg, [gens[i] for i in ids]).items()}
    opt = StackedAdam(params, spec.lr, spec.weight_decay)
    active = list(ids)
    history: dict[int, tuple[list[float], list[float]]] = {i: ([], []) for i in ids}
    done: dict[int, tuple[Params, MemberReport]] = {}
    n = data["y_tr"].shape[0]
    for epoch in range(1, spec.n_max + 1):
        order = torch.stack([torch.randperm(n, generator=gens[i]) for i in active]).to(device)
        total = torch.zeros(len(active), device=device)
        for start in range(0, n, spec.batch_size):
            idx = order[:, start:start + spec.batch_size]
            loss = preference_loss(_returns(opt.params, cfg, data["x_tr"][idx]), data["y_tr"][idx],
                                   spec.epsilon)
            loss.sum().backward()  # members share no weights: the sum gives each its own gradient
            opt.step()
            total += loss.detach() * idx.shape[1]
        with torch.no_grad():
            x_va = data["x_va"].expand(len(active), *data["x_va"].shape[1:])
            ret = _returns(opt.params, cfg, x_va)
            val = preference_loss(ret, data["y_va"], spec.epsilon).tolist()
            acc = preference_accuracy(ret.cpu(), data["y_va"].cpu()).tolist()
        train = (total / n).tolist()
        staying = []
        for row, i in enumerate(active):
            history[i][0].append(train[row])
            history[i][1].append(val[row])
            early = should_stop(epoch, train[row], val[row], spec.n_min, spec.alpha)
            stopped = early or epoch == spec.n_max
            if on_epoch is not None:
                on_epoch(i, epoch, train[row], val[row], acc[row], stopped)
            if stopped:
                weights = {k: v[row].detach().clone() for k, v in opt.params.items()}
                done[i] = (weights, MemberReport(i, epoch, early, train[row], val[row], acc[row],
                                                 train_history=history[i][0], val_history=history[i][1]))
            else:
                staying.append(row)
        if not staying:
            break
        if len(staying) < len(active):
            opt.keep(staying)
            active = [active[row] for row in staying]
    return done


def fit_ensemble(features: np.ndarray | Tensor, labels: np.ndarray | Tensor, spec: PreferenceSpec, *,
                 layout: FeatureLayout | None = None, seed: int = 0, group_size: int | None = None,
                 device: str = "cpu", on_epoch: EpochCallback | None = None, committee: bool | None = None
                 ) -> tuple[PreferenceReward, FitReport]:
    """Fit on raw pair features (P, 2, T, D) and labels (P,) in {0, 0.5, 1}; NaN labels are dropped.

    ``group_size``: members stacked per batched pass (1 = one at a time; None = 1 on a CPU, all M on a GPU).
    ``committee``: also keep every member (``reward.committee``) for the query rules; None = when
    ``spec.queries`` needs them.
    """
    started = time.perf_counter()
    x = torch.as_tensor(np.asarray(features, dtype=np.float32))
    y = torch.as_tensor(np.asarray(labels, dtype=np.float32))
    if x.ndim != 4 or x.shape[1] != 2 or y.shape != (x.shape[0],):
        raise ValueError(f"expected features (P, 2, T, D) and labels (P,), got {tuple(x.shape)}, {tuple(y.shape)}")
    usable = ~torch.isnan(y)
    x, y = x[usable], y[usable]
    if not torch.isin(y, torch.tensor([0.0, 0.5, 1.0])).all():
        raise ValueError("labels must be 0, 0.5 or 1 (NaN = dropped)")
    tr, va = split_pairs(len(y), spec.val_fraction, seed)
    flat = x[tr].reshape(-1, x.shape[-1]).double()
    mean, std = flat.mean(0).float(), flat.std(0, unbiased=False).float()
    std = torch.where(std > 1e-6, std, torch.ones_like(std))  # constant inputs (e.g. a fixed command)
    norm = ((x - mean) / std).to(device)
    data = {"x_tr": norm[tr], "y_tr": y[tr].to(device), "x_va": norm[va].unsqueeze(0), "y_va": y[va].to(device)}
    cfg = net_config(spec, x.shape[-1])
    m = spec.ensemble_size
    gens = [torch.Generator().manual_seed(seed * 1_000_003 + 7919 * i + 1) for i in range(m)]
    if group_size is None:
        group_size = 1 if torch.device(device).type == "cpu" else m
    size = max(1, min(m, group_size))
    results: dict[int, tuple[Params, MemberReport]] = {}
    for start in range(0, m, size):
        results |= _train_group(list(range(start, min(m, start + size))), cfg, spec, data, gens, on_epoch)
    members = [results[i][1] for i in range(m)]
    kept = select_members([r.val_loss for r in members], spec.keep)
    for i in kept:
        members[i].kept = True
    params = {k: torch.stack([results[i][0][k] for i in kept]) for k in results[0][0]}
    reward = PreferenceReward(cfg, params, mean.to(device), std.to(device), layout)
    if spec.queries.needs_committee if committee is None else committee:
        every = {k: torch.stack([results[i][0][k] for i in range(m)]) for k in results[0][0]}
        reward.committee = PreferenceReward(cfg, every, mean.to(device), std.to(device), layout)
    with torch.no_grad():
        val_ret = reward.segment_rewards(x[va].reshape(-1, *x.shape[2:])).sum(-1).reshape(-1, 2).cpu()
    reward.offset = offset_for(reward, x.reshape(-1, *x.shape[2:]), spec.reward_offset)
    if reward.committee is not None:
        reward.committee.offset = reward.offset
    report = FitReport(members, kept, len(tr), len(va), float(preference_accuracy(val_ret, y[va])),
                       time.perf_counter() - started, "batched" if size > 1 else "sequential",
                       spec.model_dump(mode="json"))
    reward.report = report
    return reward, report


def offset_for(reward: PreferenceReward, segments: Tensor, rule: str, chunk: int = 256) -> float:
    """The constant ``rule`` (``preference.reward_offset``) subtracts from r_p, read off the ensemble's step
    rewards of the labelled segments (N, T, D), raw features."""
    if rule == "fit":
        return 0.0
    raw = reward.offset
    with torch.no_grad():
        steps = torch.cat([reward.segment_rewards(segments[i:i + chunk]).flatten().cpu()
                           for i in range(0, len(segments), chunk)]) + raw
    return float(steps.double().mean() if rule == "zero_mean" else steps.min())


def fit_pairs(pairs: PairSet, spec: PreferenceSpec, state: StateSpec, observation: ObservationSpec | None = None,
              schema: Mapping[str, StateVar] | None = None, **kwargs: object) -> tuple[PreferenceReward, FitReport]:
    """Assemble the predictor features of a labelled pair file and fit (``fit_ensemble``'s keywords);
    ``schema`` is the robot family's state (None: the default robot's)."""
    layout = FeatureLayout.from_spec(state, observation, schema)
    features = layout.assemble(pairs.segments)
    return fit_ensemble(features, pairs.label, spec, layout=layout, **kwargs)  # type: ignore[arg-type]

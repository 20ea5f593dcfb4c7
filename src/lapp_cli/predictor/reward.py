"""The preference reward r_p used inside the rollout: the mean of the kept ensemble members.

Inputs are raw feature vectors (``FeatureLayout.assemble``); normalisation is part of the model.  Padding
(before an episode's first step, or a segment's) is a zero *normalised* input, i.e. an average state.

Rollout use, one token per step (recommended)::

    stream = reward.stream(num_envs)
    r_p = stream.step(reward.features(state))   # after env.step, on the state it produced
    stream.reset(done_ids)                       # after those envs were reset

After a refit, ``new.stream(num_envs).prime(last_steps, valid_steps)`` carries the envs' history over.
Or, with a history buffer kept elsewhere, ``reward(window, valid_steps)`` on (num_envs, seq_len, dim)
windows (seq_len tokens per env per call: several times the stream's cost for seq_len > 1).
"""

from __future__ import annotations

import io
import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from lapp_cli.io import atomic_write, atomic_write_text, load_tensors
from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.predictor.networks import NetConfig, Params, TokenStream, WindowStream, step_rewards, window_rewards
from lapp_cli.predictor.report import FitReport
from lapp_cli.spec.errors import SpecError

WEIGHTS_FILE = "weights.pt"
CONFIG_FILE = "predictor.json"
FORMAT = "lapp-predictor"
VERSION = 1


class PredictorFileError(SpecError, ValueError):
    """A predictor folder that cannot be loaded: one line naming the file (exit 2 in the CLI).  Also a
    ValueError, which is what callers of ``load`` have always caught."""


class PreferenceReward:
    def __init__(self, config: NetConfig, params: Params, mean: Tensor, std: Tensor,
                 layout: FeatureLayout | None = None, report: FitReport | None = None,
                 offset: float = 0.0) -> None:
        self.config = config
        self.params = {k: v.detach() for k, v in params.items()}
        self.mean, self.std = mean.detach().float(), std.detach().float()
        if self.mean.shape != (config.input_dim,) or self.std.shape != (config.input_dim,):
            raise ValueError(f"normalisation must have {config.input_dim} entries")
        if layout is not None and layout.dim != config.input_dim:
            raise ValueError(f"feature layout has {layout.dim} columns, the network takes {config.input_dim}")
        self.layout = layout
        self.report = report
        # subtracted from every step reward: preferences fix r_p only up to a constant
        # (preference.reward_offset chooses it)
        self.offset = float(offset)
        # every member of the fit, the kept ones included, for the query rules (None: only the kept)
        self.committee: PreferenceReward | None = None

    # ------------------------------------------------------------ facts
    @property
    def seq_len(self) -> int:
        """History steps one reward sees (1 for Markovian models)."""
        return self.config.context

    @property
    def input_dim(self) -> int:
        return self.config.input_dim

    @property
    def num_members(self) -> int:
        return next(iter(self.params.values())).shape[0]

    @property
    def device(self) -> torch.device:
        return self.mean.device

    def to(self, device: str | torch.device) -> PreferenceReward:
        moved = PreferenceReward(self.config, {k: v.to(device) for k, v in self.params.items()},
                                 self.mean.to(device), self.std.to(device), self.layout, self.report,
                                 self.offset)
        moved.committee = None if self.committee is None else self.committee.to(device)
        return moved

    @property
    def voters(self) -> PreferenceReward:
        """The members a query rule asks: the whole committee when it was kept, else the kept members."""
        return self.committee if self.committee is not None else self

    # ------------------------------------------------------------ evaluation
    def normalise(self, x: Tensor) -> Tensor:
        return (x.to(self.device, torch.float32) - self.mean) / self.std

    def features(self, arrays: Mapping[str, Any]) -> Any:
        """Raw features from named state arrays, with the layout the model was fitted on."""
        if self.layout is None:
            raise ValueError("this model was built without a feature layout; assemble features yourself")
        return self.layout.assemble(arrays)

    @torch.no_grad()
    def __call__(self, window: Tensor, valid_steps: Tensor | None = None) -> Tensor:
        """r_p (num_envs,) of the last step of each window (num_envs, S, dim), raw features.

        ``valid_steps`` (num_envs,): how many of the last steps are real; earlier ones count as padding
        (episode start).  S < seq_len is padded in front; S > seq_len uses the last seq_len steps.
        """
        x = self.normalise(window)
        if valid_steps is not None:
            keep = torch.arange(x.shape[1], device=x.device)[None, :] >= x.shape[1] - valid_steps[:, None]
            x = torch.where(keep.unsqueeze(-1), x, torch.zeros((), device=x.device))
        xs = x.unsqueeze(0).expand(self.num_members, *x.shape)
        return window_rewards(self.params, self.config, xs).mean(0) - self.offset

    @torch.no_grad()
    def member_segment_rewards(self, features: Tensor | np.ndarray) -> Tensor:
        """Per-member step rewards (C, B, T) of segments (B, T, dim), zero-padded at their start."""
        x = self.normalise(torch.as_tensor(features))
        return step_rewards(self.params, self.config,
                            x.unsqueeze(0).expand(self.num_members, *x.shape)) - self.offset

    def segment_rewards(self, features: Tensor | np.ndarray) -> Tensor:
        """Ensemble step rewards (B, T) of segments (B, T, dim) in one call each (for
        attention = "window" every window of a segment is one batch)."""
        return self.member_segment_rewards(features).mean(0)

    def stream(self, num_envs: int) -> RewardStream:
        return RewardStream(self, num_envs)

    # ------------------------------------------------------------ files
    def save(self, directory: str | Path) -> Path:
        """Write ``weights.pt`` (members, normalisation and the metadata: one atomic file, what ``load``
        reads) and ``predictor.json`` (the same metadata, for people and tools)."""
        directory = Path(directory)
        meta = json.dumps({"format": FORMAT, "version": VERSION, "config": self.config.to_json(),
                           "offset": self.offset,
                           "layout": None if self.layout is None else self.layout.to_json(),
                           "report": None if self.report is None else self.report.to_json()}, indent=1)
        payload: dict[str, Any] = {f"param.{k}": v.cpu().contiguous() for k, v in self.params.items()}
        if self.committee is not None:  # same network and normalisation, more members
            payload |= {f"committee.{k}": v.cpu().contiguous() for k, v in self.committee.params.items()}
        payload |= {"norm.mean": self.mean.cpu(), "norm.std": self.std.cpu(), "meta": meta}

        def write(fh: Any) -> None:
            buf = io.BytesIO()
            torch.save(payload, buf)
            fh.write(buf.getvalue())

        atomic_write(directory / WEIGHTS_FILE, write)
        atomic_write_text(directory / CONFIG_FILE, meta)
        return directory

    @classmethod
    def load(cls, directory: str | Path, device: str | torch.device = "cpu") -> PreferenceReward:
        """Read ``weights.pt`` as tensors and plain data only (nothing in it can run code)."""
        path = Path(directory) / WEIGHTS_FILE
        try:
            payload = load_tensors(path, "predictor weights", map_location=str(device))
        except SpecError as exc:
            raise PredictorFileError(path, None, f"cannot read predictor: {exc.message}") from None
        try:
            meta = json.loads(payload["meta"])
            if not isinstance(meta, dict) or meta.get("format") != FORMAT or meta.get("version", 0) > VERSION:
                raise PredictorFileError(path, None, f"cannot read predictor: not a {FORMAT} v{VERSION} file")
            params = {k[6:]: v for k, v in payload.items() if isinstance(k, str) and k.startswith("param.")}
            if not params or not all(isinstance(v, Tensor) for v in params.values()):
                raise ValueError("no network parameters")
            layout = None if meta["layout"] is None else FeatureLayout.from_json(meta["layout"])
            report = None if meta["report"] is None else FitReport.from_json(meta["report"])
            config = NetConfig.from_json(meta["config"])
            offset = meta.get("offset", 0.0)  # files written before the offset existed: 0
            if isinstance(offset, bool) or not isinstance(offset, (int, float)) or not np.isfinite(offset):
                raise ValueError(f"offset must be a finite number, got {offset!r}")
            model = cls(config, params, payload["norm.mean"], payload["norm.std"], layout, report, offset)
            every = {k[10:]: v for k, v in payload.items() if isinstance(k, str) and k.startswith("committee.")}
            if every:
                if set(every) != set(params) or not all(isinstance(v, Tensor) for v in every.values()):
                    raise ValueError("committee parameters do not match the network's")
                model.committee = cls(config, every, payload["norm.mean"], payload["norm.std"], layout,
                                      offset=offset)
            return model
        except PredictorFileError:
            raise
        except (KeyError, TypeError, ValueError, AttributeError, IndexError, RuntimeError, RecursionError) as exc:
            detail = str(exc).splitlines()[0][:120] if str(exc) else ""
            raise PredictorFileError(path, None, f"cannot read predictor: damaged ({type(exc).__name__}"
                                     + (f": {detail})" if detail else ")")) from None


class RewardStream:
    """Rollout helper: feed each step's raw features once; keeps per-env attention caches."""

    def __init__(self, reward: PreferenceReward, num_envs: int) -> None:
        self.reward = reward
        self.num_envs = num_envs
        cfg = reward.config
        stream = WindowStream if cfg.kind == "transformer" and cfg.attention == "window" else TokenStream
        self._tokens = stream(reward.params, cfg, num_envs)

    @torch.no_grad()
    def step(self, features: Tensor) -> Tensor:
        """r_p (num_envs,) of this step; ``features`` (num_envs, dim), raw."""
        if features.shape != (self.num_envs, self.reward.input_dim):
            raise ValueError(f"expected features ({self.num_envs}, {self.reward.input_dim}), "
                             f"got {tuple(features.shape)}")
        return self._tokens.step(self.reward.normalise(features)).mean(0) - self.reward.offset

    @torch.no_grad()
    def reset(self, ids: Tensor | None = None) -> None:
        """Envs ``ids`` (all when None) start a new episode: their history becomes padding."""
        self._tokens.reset(ids)

    @torch.no_grad()
    def prime(self, history: Tensor, valid_steps: Tensor | None = None) -> None:
        """Start from known history (num_envs, S, dim), oldest first, e.g. after swapping in a refitted
        model mid-episode; ``valid_steps`` (num_envs,) counts the real (same-episode) last steps."""
        s = history.shape[1]
        valid = torch.full((self.num_envs,), s) if valid_steps is None else valid_steps.cpu()
        self.reset()
        for t in range(s):
            self.step(history[:, t])
            not_started = (valid < s - t).nonzero().flatten()  # still before their episode began
            if len(not_started):
                self.reset(not_started.to(self.reward.device))

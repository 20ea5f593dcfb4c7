"""Reward networks with stacked weights: every tensor has a leading member axis M, so one call evaluates
(or trains) a whole ensemble with batched matmuls, and M = 1 is the one-at-a-time case.

Transformer (GPT style, pre-norm): linear input embedding, N blocks of masked self-attention + 2-layer GELU
MLP, final layer norm, linear head to one scalar per step.

How "the reward of step t sees the last L steps" is kept exact with one pass over a segment: block k
attends over a band of its own ``lookback[k]`` previous tokens, and the lookbacks sum to L - 1.  So the
receptive field of step t is exactly steps t-L+1 .. t, and a token's value in a block never depends on
which window it is looked at from.  Hence (1) one banded pass over a segment equals evaluating every
window on its own (the test proves it), and (2) in a rollout each step's token is computed once, keys and
values cached.  (With a full-width band in every block the receptive field would grow to N(L-1)+1 steps;
with window-relative absolute positions no token could be shared between windows.)  Positions are
sinusoidal, applied as rotations of queries and keys (rotary encoding), so attention sees relative
offsets only.  Segments are zero-padded (in normalised input space) with L-1 steps at their start; each
block drops the leading tokens no later block needs.  L = 1: every lookback is 0, attention reduces to its
value projection (no mask, no softmax) — the Markovian fast path.

``attention = "window"`` is the paper's network instead (``forward_windows``): the reward of step t is the
last output of its own zero-padded window of L steps, with sinusoidal positions 0 .. L-1 added to the
embedded inputs and causal attention over the whole window in every block.  Window-relative positions
mean no token is shared between windows, so every window is computed on its own: L times the tokens of
the banded pass, batched into one call for fitting; rollouts cache only the input embeddings.

MLP (ablation): a per-step MLP, Markovian by construction.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

Params = dict[str, Tensor]


@dataclass(frozen=True)
class NetConfig:
    kind: str  # "transformer" | "mlp"
    input_dim: int
    seq_len: int = 1
    layers: int = 6
    embed_dim: int = 128
    heads: int = 8
    mlp_hidden: tuple[int, ...] = field(default_factory=lambda: (256, 256))
    attention: str = "banded"  # "banded" (one pass, rotary, lookbacks) | "window" (the paper's network)

    def __post_init__(self) -> None:
        if self.kind not in ("transformer", "mlp"):
            raise ValueError(f"unknown predictor {self.kind!r}")
        if self.attention not in ("banded", "window"):
            raise ValueError(f"unknown attention {self.attention!r}")
        if self.kind == "transformer" and self.embed_dim % self.heads:
            raise ValueError(f"embed_dim ({self.embed_dim}) must be divisible by heads ({self.heads})")

    @property
    def context(self) -> int:
        """Steps one reward sees: seq_len for the transformer, 1 for the (Markovian) MLP."""
        return self.seq_len if self.kind == "transformer" else 1

    @property
    def lookbacks(self) -> tuple[int, ...]:
        """Previous tokens each block attends to; they sum to context - 1, earlier blocks get the rest."""
        base, extra = divmod(self.context - 1, self.layers)
        return tuple(base + (k < extra) for k in range(self.layers))

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "mlp_hidden": list(self.mlp_hidden)}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> NetConfig:
        return cls(**{**data, "mlp_hidden": tuple(data["mlp_hidden"])})


# ---------------------------------------------------------------- initialisation

def init_params(cfg: NetConfig, generators: list[torch.Generator]) -> Params:
    """Fresh weights, one member per generator (so member i is the same whether trained alone or stacked)."""
    members = [_init_transformer(cfg, g) if cfg.kind == "transformer" else _init_mlp(cfg, g)
               for g in generators]
    return {k: torch.stack([m[k] for m in members]) for k in members[0]}


def _normal(shape: tuple[int, ...], std: float, g: torch.Generator) -> Tensor:
    return torch.randn(shape, generator=g) * std


def _init_transformer(cfg: NetConfig, g: torch.Generator) -> Params:
    d, e = cfg.input_dim, cfg.embed_dim
    resid_std = 0.02 / math.sqrt(2 * cfg.layers)  # GPT-2: shrink the residual-stream writes with depth
    p: Params = {"embed.w": _normal((d, e), 1 / math.sqrt(d), g), "embed.b": torch.zeros(1, e)}
    for k in range(cfg.layers):
        p |= {f"{k}.ln1.w": torch.ones(1, e), f"{k}.ln1.b": torch.zeros(1, e),
              f"{k}.qkv.w": _normal((e, 3 * e), 0.02, g), f"{k}.qkv.b": torch.zeros(1, 3 * e),
              f"{k}.proj.w": _normal((e, e), resid_std, g), f"{k}.proj.b": torch.zeros(1, e),
              f"{k}.ln2.w": torch.ones(1, e), f"{k}.ln2.b": torch.zeros(1, e),
              f"{k}.fc.w": _normal((e, 4 * e), 0.02, g), f"{k}.fc.b": torch.zeros(1, 4 * e),
              f"{k}.out.w": _normal((4 * e, e), resid_std, g), f"{k}.out.b": torch.zeros(1, e)}
    p |= {"lnf.w": torch.ones(1, e), "lnf.b": torch.zeros(1, e),
          "head.w": _normal((e, 1), 0.02, g), "head.b": torch.zeros(1, 1)}
    return p


def _init_mlp(cfg: NetConfig, g: torch.Generator) -> Params:
    sizes = [cfg.input_dim, *cfg.mlp_hidden, 1]
    p: Params = {}
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        p[f"mlp{i}.w"] = _normal((a, b), 1 / math.sqrt(a), g)
        p[f"mlp{i}.b"] = torch.zeros(1, b)
    return p


# ---------------------------------------------------------------- building blocks (x: (M, N, features))

def _linear(x: Tensor, p: Params, name: str) -> Tensor:
    return torch.baddbmm(p[f"{name}.b"], x, p[f"{name}.w"])


def _norm(x: Tensor, p: Params, name: str) -> Tensor:
    return F.layer_norm(x, x.shape[-1:]) * p[f"{name}.w"] + p[f"{name}.b"]


def _rope_tables(positions: Tensor, head_dim: int) -> tuple[Tensor, Tensor]:
    """cos/sin (..., head_dim // 2) of the sinusoidal angles pos / 10000^(2i/head_dim), for positions (...).
    Angles in float64: a step far into an episode keeps the precision of one near its start."""
    half = head_dim // 2
    inv_freq = 10000.0 ** (-torch.arange(half, dtype=torch.float64, device=positions.device) * 2 / head_dim)
    angles = positions.to(torch.float64).unsqueeze(-1) * inv_freq
    return angles.cos().float(), angles.sin().float()


def _rotate(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate pairs (i, i + half) of the last axis by the given angles; an odd last channel is left as is."""
    half = cos.shape[-1]
    a, b, rest = x[..., :half], x[..., half:2 * half], x[..., 2 * half:]
    return torch.cat([a * cos - b * sin, a * sin + b * cos, rest], dim=-1)


def _mlp_block(h: Tensor, p: Params, k: int) -> Tensor:
    return h + _linear(F.gelu(_linear(_norm(h, p, f"{k}.ln2"), p, f"{k}.fc")), p, f"{k}.out")


def _value_only(a: Tensor, p: Params, k: int, e: int) -> Tensor:
    """Attention over a single token is its value: skip queries, keys and softmax."""
    w, b = p[f"{k}.qkv.w"][:, :, 2 * e:], p[f"{k}.qkv.b"][:, :, 2 * e:]
    return _linear(torch.baddbmm(b, a, w), p, f"{k}.proj")


# ---------------------------------------------------------------- forward passes

def forward_tokens(p: Params, cfg: NetConfig, x: Tensor) -> Tensor:
    """Rewards (M, B, S - (context - 1)) for normalised inputs x (M, B, S, input_dim).

    Output j is the reward of token j + context - 1, computed from tokens j .. j + context - 1 only; pad
    the input with context - 1 zero steps in front to get one reward per step.
    """
    m, b, s, _ = x.shape
    if cfg.kind == "mlp":
        h = x.reshape(m, b * s, -1)
        n_layers = len(cfg.mlp_hidden) + 1
        for i in range(n_layers):
            h = _linear(h, p, f"mlp{i}")
            if i < n_layers - 1:
                h = F.gelu(h)
        return h.reshape(m, b, s)
    if cfg.attention == "window":
        return forward_windows(p, cfg, x)
    e, heads = cfg.embed_dim, cfg.heads
    hd = e // heads
    h = _linear(x.reshape(m, b * s, -1), p, "embed")
    for k, lb in enumerate(cfg.lookbacks):
        a = _norm(h, p, f"{k}.ln1")
        if lb == 0:
            h = h + _value_only(a, p, k, e)
        else:
            qkv = _linear(a, p, f"{k}.qkv").reshape(m * b, s, 3, heads, hd).permute(2, 0, 3, 1, 4)
            q, key, v = qkv[0][:, :, lb:], qkv[1], qkv[2]  # queries only where later blocks need them
            pos = torch.arange(s, device=x.device)
            cos, sin = _rope_tables(pos, hd)
            q, key = _rotate(q, cos[lb:], sin[lb:]), _rotate(key, cos, sin)
            offset = pos[lb:, None] - pos[None, :]
            band = (offset >= 0) & (offset <= lb)
            att = F.scaled_dot_product_attention(q, key, v, attn_mask=band)
            s -= lb
            att = att.permute(0, 2, 1, 3).reshape(m, b * s, e)
            h = h.reshape(m, b, s + lb, e)[:, :, lb:].reshape(m, b * s, e) + _linear(att, p, f"{k}.proj")
        h = _mlp_block(h, p, k)
    return _linear(_norm(h, p, "lnf"), p, "head").reshape(m, b, s)


def step_rewards(p: Params, cfg: NetConfig, x: Tensor) -> Tensor:
    """Per-step rewards (M, B, T) of whole segments x (M, B, T, input_dim), zero-padded at the start."""
    pad = cfg.context - 1
    if pad:
        x = F.pad(x, (0, 0, pad, 0))
    return forward_tokens(p, cfg, x)


def window_rewards(p: Params, cfg: NetConfig, x: Tensor) -> Tensor:
    """Reward (M, N) of the last step of each window x (M, N, S, input_dim); S < context is zero-padded."""
    need = cfg.context
    s = x.shape[2]
    x = x[:, :, s - need:] if s > need else F.pad(x, (0, 0, need - s, 0))
    return forward_tokens(p, cfg, x)[:, :, -1]


# ---------------------------------------------------------------- streaming (one token per step)

class TokenStream:
    """Per-env ring buffers of the keys and values of the last ``lookback[k] + 1`` tokens of every block.

    ``step(x)`` computes only the new token of each env through every block: the same result as
    ``step_rewards`` over the env's history, at 1/L of the cost of re-evaluating the window.  Keys are
    stored already rotated to their step's position in the episode (angles in float64, so long episodes
    lose no precision), so nothing cached is touched again.  Attention is order-free, so all envs share
    one ring pointer: every env overwrites the same (its oldest) slot, and a reset lays the pads out
    around the pointer.  Envs are processed in chunks, which keeps the working set in cache.
    """

    def __init__(self, p: Params, cfg: NetConfig, num_envs: int, chunk: int = 256) -> None:
        self.p, self.cfg, self.num_envs, self.chunk = p, cfg, num_envs, chunk
        first = next(iter(p.values()))
        self.members, device = first.shape[0], first.device
        self.pos = torch.zeros(num_envs, dtype=torch.long, device=device)  # step index in the episode
        self.steps = 0  # ring pointer = steps mod slots
        self.cache: dict[int, tuple[Tensor, Tensor]] = {}
        self._pad: dict[int, tuple[Tensor, Tensor]] = {}
        if cfg.kind == "transformer":
            hd = cfg.embed_dim // cfg.heads
            for k, (pk, pv) in self._pad_keys_values(device).items():
                slots = cfg.lookbacks[k] + 1
                # pads at positions -slots .. -1; the one at -slots is overwritten by step 0 before use
                cos, sin = _rope_tables(torch.arange(slots, device=device) - slots, hd)
                pk, pv = (t.unsqueeze(2).expand(*t.shape[:2], slots, hd) for t in (pk, pv))
                self._pad[k] = (_rotate(pk, cos, sin), pv.contiguous())
                shape = (self.members, num_envs, cfg.heads, slots, hd)
                self.cache[k] = (torch.empty(shape, device=device), torch.empty(shape, device=device))
            self.reset()

    def _pad_keys_values(self, device: torch.device) -> dict[int, tuple[Tensor, Tensor]]:
        """Unrotated keys/values (M, H, hd) of a zero pad step in every attending block.  Pads only see pads,
        whose values are equal, so attention returns that value: a pad follows the attention-free path."""
        cfg, p = self.cfg, self.p
        e, heads = cfg.embed_dim, cfg.heads
        h = _linear(torch.zeros(self.members, 1, cfg.input_dim, device=device), p, "embed")
        out = {}
        for k, lb in enumerate(cfg.lookbacks):
            a = _norm(h, p, f"{k}.ln1")
            if lb:
                qkv = _linear(a, p, f"{k}.qkv").reshape(self.members, 3, heads, e // heads)
                out[k] = (qkv[:, 1], qkv[:, 2])
            h = _mlp_block(h + _value_only(a, p, k, e), p, k)
        return out

    def reset(self, ids: Tensor | None = None) -> None:
        """Forget the history of envs ``ids`` (all when None): their next window starts with padding."""
        sel = slice(None) if ids is None else ids
        self.pos[sel] = 0
        for k, (ck, cv) in self.cache.items():
            pk, pv = self._pad[k]
            shift = self.steps % pk.shape[2]  # the pad at -slots goes where the next step writes
            ck[:, sel] = pk.roll(shift, dims=2).unsqueeze(1)
            cv[:, sel] = pv.unsqueeze(1)

    def step(self, x: Tensor) -> Tensor:
        """Rewards (M, num_envs) of the newest step, x: normalised inputs (num_envs, input_dim)."""
        out = torch.cat([self._step(x[a:a + self.chunk], slice(a, a + self.chunk))
                         for a in range(0, x.shape[0], self.chunk)], dim=1)
        self.pos += 1
        self.steps += 1
        return out

    def _step(self, x: Tensor, envs: slice) -> Tensor:
        cfg, p, m = self.cfg, self.p, self.members
        xs = x.unsqueeze(0).expand(m, *x.shape)
        if cfg.kind == "mlp":
            return forward_tokens(p, cfg, xs.unsqueeze(2))[:, :, 0]
        e, heads = cfg.embed_dim, cfg.heads
        hd, n = e // heads, x.shape[0]
        cos, sin = (t.unsqueeze(1) for t in _rope_tables(self.pos[envs], hd))  # (n, 1, half): over heads
        h = _linear(xs, p, "embed")
        for k, lb in enumerate(cfg.lookbacks):
            a = _norm(h, p, f"{k}.ln1")
            if lb == 0:
                h = h + _value_only(a, p, k, e)
            else:
                q, key, v = _linear(a, p, f"{k}.qkv").reshape(m, n, 3, heads, hd).unbind(2)
                ck, cv = (c[:, envs] for c in self.cache[k])
                slot = self.steps % (lb + 1)
                ck[:, :, :, slot] = _rotate(key, cos, sin)
                cv[:, :, :, slot] = v
                # one query over lookback + 1 keys: elementwise beats matmul kernels at these sizes
                q = _rotate(q, cos, sin).unsqueeze(3) * (1 / math.sqrt(hd))
                w = (q * ck).sum(-1, keepdim=True).softmax(dim=3)
                h = h + _linear((w * cv).sum(3).reshape(m, n, e), p, f"{k}.proj")
            h = _mlp_block(h, p, k)
        return _linear(_norm(h, p, "lnf"), p, "head").squeeze(-1)


# ---------------------------------------------------------------- the paper's network: one window per reward

def sinusoid_table(length: int, dim: int, device: torch.device | None = None) -> Tensor:
    """Sinusoidal position encodings (length, dim): sin on even channels, cos on odd ones, as in the original
    transformer; added to the embedded inputs at window positions 0 .. length - 1."""
    pos = torch.arange(length, dtype=torch.float64, device=device)[:, None]
    freq = 10000.0 ** (-torch.arange(0, dim, 2, dtype=torch.float64, device=device) / dim)
    table = torch.zeros(length, dim, dtype=torch.float64, device=device)
    table[:, 0::2] = (pos * freq).sin()
    table[:, 1::2] = (pos * freq[: dim // 2]).cos()
    return table.float()


def _window_blocks(p: Params, cfg: NetConfig, h: Tensor) -> Tensor:
    """Embedded windows h (M, N, L, e), positions added, through every block with causal attention over the
    whole window; returns the last token's output (M, N, e).  The last block computes only that token."""
    m, n, length, e = h.shape
    heads = cfg.heads
    hd = e // heads
    for k in range(cfg.layers):
        last = k == cfg.layers - 1
        a = _norm(h.reshape(m, n * length, e), p, f"{k}.ln1")
        if length == 1:  # a one-step window (Markovian): attention over one token is its value
            h = _mlp_block(h.reshape(m, n, e) + _value_only(a, p, k, e), p, k).reshape(m, n, 1, e)
            continue
        qkv = _linear(a, p, f"{k}.qkv").reshape(m * n, length, 3, heads, hd).permute(2, 0, 3, 1, 4)
        q, key, v = qkv[0], qkv[1], qkv[2]
        if last:  # the newest token sees the whole window: no mask needed
            att = F.scaled_dot_product_attention(q[:, :, -1:], key, v)
            h = h[:, :, -1:]
            length = 1
        else:
            att = F.scaled_dot_product_attention(q, key, v, is_causal=True)
        att = att.permute(0, 2, 1, 3).reshape(m, n * length, e)
        h = h.reshape(m, n * length, e) + _linear(att, p, f"{k}.proj")
        h = _mlp_block(h, p, k).reshape(m, n, length, e)
    return h[:, :, -1]


def forward_windows(p: Params, cfg: NetConfig, x: Tensor) -> Tensor:
    """Rewards (M, B, S - (context - 1)) as ``forward_tokens``, with the paper's network: the reward of token
    j + context - 1 is the last output of the window of tokens j .. j + context - 1 on its own (positions
    0 .. context - 1, full causal attention in every block).  All windows of all segments are one batch."""
    m, b, _, d = x.shape
    length = cfg.context
    windows = x.unfold(2, length, 1).permute(0, 1, 2, 4, 3)  # (M, B, S - L + 1, L, d), a view
    n = windows.shape[2]
    h = _linear(windows.reshape(m, b * n * length, d), p, "embed").reshape(m, b * n, length, -1)
    h = h + sinusoid_table(length, cfg.embed_dim, x.device)
    return _linear(_norm(_window_blocks(p, cfg, h), p, "lnf"), p, "head").reshape(m, b, n)


class WindowStream:
    """Rollout rewards of the paper's network: per env, the embeddings of its last ``context`` inputs (an
    input's embedding does not depend on its place in the window, so each is computed once); each step adds
    the new one, the positions, and runs the blocks over the window.  A reset refills an env with the
    embedding of a zero pad step, as the zero-padded segments of fitting start."""

    def __init__(self, p: Params, cfg: NetConfig, num_envs: int, chunk: int = 256) -> None:
        self.p, self.cfg, self.num_envs, self.chunk = p, cfg, num_envs, chunk
        first = next(iter(p.values()))
        self.members, device = first.shape[0], first.device
        self.pad = _linear(torch.zeros(self.members, 1, cfg.input_dim, device=device), p, "embed")  # (M, 1, e)
        self.window = torch.empty(self.members, num_envs, cfg.context, cfg.embed_dim, device=device)
        self.positions = sinusoid_table(cfg.context, cfg.embed_dim, device)
        self.reset()

    def reset(self, ids: Tensor | None = None) -> None:
        sel = slice(None) if ids is None else ids
        self.window[:, sel] = self.pad.unsqueeze(2)

    def step(self, x: Tensor) -> Tensor:
        """Rewards (M, num_envs) of the newest step, x: normalised inputs (num_envs, input_dim)."""
        m = self.members
        new = _linear(x.unsqueeze(0).expand(m, *x.shape), self.p, "embed")  # (M, n, e)
        self.window = torch.cat([self.window[:, :, 1:], new.unsqueeze(2)], dim=2)
        out = []
        for a in range(0, self.num_envs, self.chunk):
            h = self.window[:, a:a + self.chunk] + self.positions
            out.append(_linear(_norm(_window_blocks(self.p, self.cfg, h), self.p, "lnf"), self.p, "head")[..., 0])
        return torch.cat(out, dim=1)

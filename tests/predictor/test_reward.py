"""PreferenceReward: every step equals its own window in a naive loop, streaming and windows match the segment
pass, save/load is bit-identical and damaged weights are refused in one line."""

from __future__ import annotations

import math
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch

from lapp_cli.predictor import FeatureLayout, NetConfig, PreferenceReward
from lapp_cli.predictor.fitting import fit_ensemble
from lapp_cli.predictor.networks import init_params
from lapp_cli.predictor.synthetic import labelled_pairs
from lapp_cli.spec.errors import SpecError
from lapp_cli.spec.models import PreferenceSpec, StateSpec
from tests.conftest import MUTATIONS_PER_READER, fuzz

torch.set_num_threads(1)


def random_reward(seq_len: int, layers: int, dim: int = 5, members: int = 2, kind: str = "transformer",
                  seed: int = 0, attention: str = "banded") -> PreferenceReward:
    cfg = NetConfig(kind, dim, seq_len, layers, 16, 4, (12, 12), attention)
    params = init_params(cfg, [torch.Generator().manual_seed(seed + i) for i in range(members)])
    # larger weights than the init so that every block visibly matters
    params = {k: v * 8 if k.endswith(".w") and "ln" not in k else v for k, v in params.items()}
    gen = torch.Generator().manual_seed(seed + 99)
    return PreferenceReward(cfg, params, torch.randn(dim, generator=gen), torch.rand(dim, generator=gen) + 0.5)


def reference_layers(r: PreferenceReward) -> tuple[Any, Any]:
    """Layer norm and linear layer of member m, written out for the naive references below."""

    def ln(x: torch.Tensor, name: str, m: int) -> torch.Tensor:
        y = (x - x.mean(-1, keepdim=True)) / torch.sqrt(x.var(-1, unbiased=False, keepdim=True) + 1e-5)
        return y * r.params[f"{name}.w"][m, 0] + r.params[f"{name}.b"][m, 0]

    def lin(x: torch.Tensor, name: str, m: int) -> torch.Tensor:
        return x @ r.params[f"{name}.w"][m] + r.params[f"{name}.b"][m, 0]

    return ln, lin


def naive_window_reward(r: PreferenceReward, window: torch.Tensor) -> torch.Tensor:
    """Independent reference: one window (L, D) of normalised inputs, evaluated on its own, position by
    position with explicit loops; every block's band truncated at the window's left edge."""
    cfg, L = r.config, window.shape[0]
    e, heads = cfg.embed_dim, cfg.heads
    hd = e // heads

    ln, lin = reference_layers(r)

    def rot(v: torch.Tensor, pos: int) -> torch.Tensor:  # rotary: pair (i, i + hd/2) as a complex number
        half = hd // 2
        ang = pos * 10000.0 ** (-2 * torch.arange(half, dtype=torch.float64) / hd)
        z = torch.complex(v[:half].double(), v[half:].double()) * torch.exp(1j * ang)
        return torch.cat([z.real, z.imag]).float()

    out = []
    for m in range(r.num_members):
        h = lin(window, "embed", m)
        for k, lb in enumerate(cfg.lookbacks):
            q, key, v = lin(ln(h, f"{k}.ln1", m), f"{k}.qkv", m).split(e, dim=-1)
            att = torch.zeros(L, e)
            for i in range(L):
                js = list(range(max(0, i - lb), i + 1))
                for hh in range(heads):
                    sl = slice(hh * hd, (hh + 1) * hd)
                    s = torch.stack([rot(q[i, sl], i) @ rot(key[j, sl], j) for j in js]) / math.sqrt(hd)
                    att[i, sl] = (s.softmax(0)[:, None] * v[js, sl]).sum(0)
            h = h + lin(att, f"{k}.proj", m)
            a = ln(h, f"{k}.ln2", m)
            h = h + lin(torch.nn.functional.gelu(lin(a, f"{k}.fc", m)), f"{k}.out", m)
        out.append(lin(ln(h, "lnf", m), "head", m)[-1, 0])
    return torch.stack(out).mean()


def naive_paper_window_reward(r: PreferenceReward, window: torch.Tensor) -> torch.Tensor:
    """Independent reference of the paper's network: one window (L, D), sinusoidal positions 0 .. L-1 added
    to the embedded inputs, causal attention over the whole window in every block, explicit loops."""
    cfg, L = r.config, window.shape[0]
    e, heads = cfg.embed_dim, cfg.heads
    hd = e // heads

    ln, lin = reference_layers(r)

    position = torch.zeros(L, e)
    for pos in range(L):
        for i in range(e):
            angle = pos / 10000.0 ** ((i - i % 2) / e)
            position[pos, i] = math.sin(angle) if i % 2 == 0 else math.cos(angle)
    out = []
    for m in range(r.num_members):
        h = lin(window, "embed", m) + position
        for k in range(cfg.layers):
            q, key, v = lin(ln(h, f"{k}.ln1", m), f"{k}.qkv", m).split(e, dim=-1)
            att = torch.zeros(L, e)
            for i in range(L):
                for hh in range(heads):
                    sl = slice(hh * hd, (hh + 1) * hd)
                    s = torch.stack([q[i, sl] @ key[j, sl] for j in range(i + 1)]) / math.sqrt(hd)
                    att[i, sl] = (s.softmax(0)[:, None] * v[: i + 1, sl]).sum(0)
            h = h + lin(att, f"{k}.proj", m)
            a = ln(h, f"{k}.ln2", m)
            h = h + lin(torch.nn.functional.gelu(lin(a, f"{k}.fc", m)), f"{k}.out", m)
        out.append(lin(ln(h, "lnf", m), "head", m)[-1, 0])
    return torch.stack(out).mean()


@pytest.mark.unit
@pytest.mark.parametrize(("seq_len", "layers"), [(8, 3), (5, 6), (8, 1), (1, 2)])
@pytest.mark.parametrize("attention", ["banded", "window"])
def test_every_step_equals_its_own_window_in_a_naive_loop(seq_len: int, layers: int, attention: str) -> None:
    """One call over whole segments (a banded pass; for attention = "window" every window batched) gives, for
    each step, the naive loop over that step's own zero-padded window (the padding included)."""
    r = random_reward(seq_len, layers, attention=attention)
    reference = naive_window_reward if attention == "banded" else naive_paper_window_reward
    feats = torch.randn(2, 11, 5, generator=torch.Generator().manual_seed(3))
    rewards = r.segment_rewards(feats)
    assert rewards.shape == (2, 11)
    x = r.normalise(feats)
    for b in range(2):
        padded = torch.cat([torch.zeros(seq_len - 1, 5), x[b]])
        for t in range(11):
            ref = reference(r, padded[t:t + seq_len])
            assert torch.allclose(rewards[b, t], ref, atol=2e-5, rtol=1e-4), (b, t)
    if attention == "window" and seq_len > 1:  # same weights, the other function class
        assert not torch.allclose(random_reward(seq_len, layers).segment_rewards(feats), rewards, atol=1e-3)


@pytest.mark.unit
@pytest.mark.parametrize(("seq_len", "layers", "kind", "attention"), [
    (8, 6, "transformer", "banded"), (6, 2, "transformer", "banded"), (1, 2, "transformer", "banded"),
    (1, 2, "mlp", "banded"), (8, 6, "transformer", "window"), (6, 2, "transformer", "window")])
def test_stream_and_windows_match_the_segment_pass(seq_len: int, layers: int, kind: str, attention: str) -> None:
    r = random_reward(seq_len, layers, kind=kind, attention=attention)
    n, steps = 3, 14
    feats = torch.randn(n, steps, 5, generator=torch.Generator().manual_seed(5))
    starts = {0: [0], 1: [0, 6], 2: [0, 3, 4]}  # episode starts per env (resets before these steps)
    stream = r.stream(n)
    streamed = []
    for t in range(steps):
        reset = torch.tensor([e for e, s in starts.items() if t in s[1:]], dtype=torch.long)
        if len(reset):
            stream.reset(reset)
        streamed.append(stream.step(feats[:, t]))
    streamed_t = torch.stack(streamed, 1)
    for env, s in starts.items():
        for a, b in zip(s, [*s[1:], steps], strict=True):
            episode = r.segment_rewards(feats[env:env + 1, a:b])[0]
            assert torch.allclose(streamed_t[env, a:b], episode, atol=1e-5), (env, a)
            for t in range(a, b):  # a history window with its padding marked
                lo = max(0, t - seq_len + 1)
                window = torch.zeros(1, seq_len, 5)
                window[0, seq_len - (t + 1 - lo):] = feats[env, lo:t + 1]
                valid = torch.tensor([min(t - a + 1, seq_len)])
                assert torch.allclose(r(window, valid)[0], episode[t - a], atol=1e-5)


@pytest.mark.unit
def test_stream_primed_with_history_continues_it() -> None:
    r = random_reward(6, 2)
    feats = torch.randn(3, 12, 5, generator=torch.Generator().manual_seed(8))
    start = torch.tensor([0, 4, 8])  # where each env's episode began
    reference = [r.segment_rewards(feats[e:e + 1, start[e]:])[0, 10 - start[e]:] for e in range(3)]
    stream = r.stream(3)
    stream.prime(feats[:, 5:10], valid_steps=torch.clamp(10 - start, max=5))
    got = torch.stack([stream.step(feats[:, 10]), stream.step(feats[:, 11])], 1)
    assert torch.allclose(got, torch.stack(reference), atol=1e-5)


@pytest.mark.unit
def test_markovian_models_take_one_step() -> None:
    for r in (random_reward(1, 3), random_reward(8, 3, kind="mlp")):
        assert r.seq_len == 1 and set(r.config.lookbacks) <= {0}
        feats = torch.randn(4, 6, 5, generator=torch.Generator().manual_seed(6))
        per_step = torch.stack([r(feats[:, t:t + 1]) for t in range(6)], 1)
        assert torch.allclose(per_step, r.segment_rewards(feats), rtol=1e-5, atol=1e-4)


@pytest.mark.integration
def test_save_load_gives_bit_identical_outputs(tmp_path) -> None:
    pairs = labelled_pairs(40, steps=10, kind="touchdowns", seed=2)
    layout = FeatureLayout.from_spec(StateSpec())
    spec = PreferenceSpec(seq_len=4, layers=2, embed_dim=16, heads=4, ensemble_size=3, keep=2, n_min=1,
                          n_max=3, batch_size=16)
    reward, report = fit_ensemble(layout.assemble(pairs.segments), pairs.label, spec, layout=layout)
    loaded = PreferenceReward.load(reward.save(tmp_path / "pred"))
    feats = torch.as_tensor(layout.assemble(pairs.segments)[:, 0])
    assert torch.equal(loaded.segment_rewards(feats), reward.segment_rewards(feats))
    assert torch.equal(loaded(feats[:, -4:]), reward(feats[:, -4:]))
    s1, s2 = reward.stream(len(feats)), loaded.stream(len(feats))
    for t in range(feats.shape[1]):
        assert torch.equal(s1.step(feats[:, t]), s2.step(feats[:, t]))
    assert loaded.report == report and loaded.layout == layout and loaded.config == reward.config
    assert loaded.num_members == 2
    (tmp_path / "pred" / "weights.pt").write_bytes(b"garbage")
    with pytest.raises(ValueError, match="cannot read predictor"):
        PreferenceReward.load(tmp_path / "pred")


@pytest.mark.unit
def test_predictor_reader_refuses_damaged_weights_in_one_line(tmp_path: Path) -> None:
    cfg = NetConfig("transformer", 5, 8, 1, 16, 4, (12, 12))
    params = init_params(cfg, [torch.Generator().manual_seed(i) for i in range(2)])
    saved = PreferenceReward(cfg, params, torch.zeros(5), torch.ones(5)).save(tmp_path / "saved")
    original = (saved / "weights.pt").read_bytes()
    target = tmp_path / "fuzzed"
    target.mkdir()
    shutil.copy(saved / "predictor.json", target / "predictor.json")
    refused = fuzz(original, target / "weights.pt", lambda p: PreferenceReward.load(p.parent),
                   (ValueError, SpecError), seed=14)
    assert refused > MUTATIONS_PER_READER // 3

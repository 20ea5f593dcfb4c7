"""The ensemble fit (paper Algorithm 1) learns hidden preferences, and stops and selects by the rule; the
noisy Bradley-Terry loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lapp_cli.predictor import FeatureLayout, fit_ensemble, select_members, should_stop, stop_epoch
from lapp_cli.predictor.fitting import preference_loss
from lapp_cli.predictor.synthetic import hidden_rewards, labelled_pairs, segments
from lapp_cli.spec.models import PreferenceSpec, StateSpec

torch.set_num_threads(1)


LAYOUT = FeatureLayout.from_spec(StateSpec())


def small(**overrides: object) -> PreferenceSpec:
    base = {"layers": 2, "embed_dim": 32, "heads": 4, "ensemble_size": 3, "keep": 2, "n_min": 10, "n_max": 40,
            "batch_size": 64, "lr": 3e-3}
    return PreferenceSpec(**{**base, **overrides})


def fit(kind: str, spec: PreferenceSpec, n_pairs: int = 300, seed: int = 1, **kw: object):
    pairs = labelled_pairs(n_pairs, kind=kind, seed=seed)
    return fit_ensemble(LAYOUT.assemble(pairs.segments), pairs.label, spec, layout=LAYOUT, seed=seed, **kw)


def held_out(kind: str, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    seg = segments(n, 24, kind, np.random.default_rng(12345))
    return LAYOUT.assemble(seg), hidden_rewards(seg, kind).sum(-1)


def spearman(a: np.ndarray, b: np.ndarray) -> float:
    def rank(x: np.ndarray) -> np.ndarray:
        return np.argsort(np.argsort(x))

    return float(np.corrcoef(rank(a), rank(b))[0, 1])


def pair_accuracy(pred: np.ndarray, true: np.ndarray) -> float:
    pred, true = pred.reshape(-1, 2), true.reshape(-1, 2)
    strict = true[:, 0] != true[:, 1]
    return float(((pred[:, 1] > pred[:, 0]) == (true[:, 1] > true[:, 0]))[strict].mean())


@pytest.mark.integration
@pytest.mark.parametrize("predictor", ["transformer", "mlp"])
def test_learns_a_hidden_markovian_preference(predictor: str) -> None:
    reward, report = fit("markovian", small(predictor=predictor, mlp_hidden=[64, 64]))
    feats, returns = held_out("markovian")
    predicted = reward.segment_rewards(feats).sum(-1).numpy()
    assert spearman(predicted, returns) > 0.9
    assert report.val_accuracy > 0.8


@pytest.mark.integration
def test_history_preference_needs_a_window() -> None:
    markov, rep1 = fit("touchdowns", small(seq_len=1))
    window, rep8 = fit("touchdowns", small(seq_len=8))
    assert markov.seq_len == 1 and window.seq_len == 8
    assert rep8.val_accuracy > rep1.val_accuracy + 0.3
    feats, returns = held_out("touchdowns")
    acc1 = pair_accuracy(markov.segment_rewards(feats).sum(-1).numpy(), returns)
    acc8 = pair_accuracy(window.segment_rewards(feats).sum(-1).numpy(), returns)
    assert acc8 > 0.85 and acc1 < 0.65  # contact states alone carry no cadence information


@pytest.mark.unit
def test_stop_rule_and_selection_on_controlled_losses() -> None:
    # the rule needs MORE than n_min epochs done and val strictly above alpha * train
    assert not should_stop(3, 1.0, 5.0, n_min=3, alpha=1.3)
    assert should_stop(4, 1.0, 1.31, n_min=3, alpha=1.3)
    assert not should_stop(4, 1.0, 1.3, n_min=3, alpha=1.3)
    train = [1.0] * 10
    assert stop_epoch(train, [2.0, 2.0, 2.0, 1.2, 1.35, 2.0] + [1.0] * 4, 3, 10, 1.3) == 5
    assert stop_epoch(train, [1.0] * 10, 3, 6, 1.3) == 6  # never fires: n_max
    assert stop_epoch(train, [9.0] * 10, 0, 10, 1.3) == 1  # n_min 0: from the first epoch on
    with pytest.raises(ValueError, match="before the member stops"):
        stop_epoch(train[:2], [1.0, 1.0], 3, 10, 1.3)
    assert select_members([0.5, 0.2, 0.9, 0.2, 0.1], 3) == [1, 3, 4]
    assert select_members([0.3, 0.3, 0.3], 2) == [0, 1]  # ties: lower index first
    with pytest.raises(ValueError):
        select_members([0.1], 2)


@pytest.mark.integration
def test_fit_stops_and_keeps_members_by_the_rule() -> None:
    spec = small(ensemble_size=5, keep=2, n_min=3, n_max=15, lr=1e-2, batch_size=16)
    reward, report = fit("markovian", spec, n_pairs=80)  # little data: members overfit, the rule fires
    assert any(m.stopped_early for m in report.members)
    for m in report.members:
        assert len(m.train_history) == len(m.val_history) == m.epochs
        assert m.epochs == stop_epoch(m.train_history, m.val_history, spec.n_min, spec.n_max, spec.alpha)
        assert m.stopped_early == should_stop(m.epochs, m.train_history[-1], m.val_history[-1], spec.n_min,
                                              spec.alpha)
        assert (m.train_loss, m.val_loss) == (m.train_history[-1], m.val_history[-1])
    kept = select_members([m.val_loss for m in report.members], spec.keep)
    assert report.kept == kept and [m.kept for m in report.members] == [i in kept for i in range(5)]
    assert reward.num_members == 2

    patient = spec.model_copy(update={"alpha": 1e6, "n_max": 6})  # the rule can never fire: N_max
    _, report = fit("markovian", patient, n_pairs=80)
    assert all(m.epochs == 6 and not m.stopped_early for m in report.members)


@pytest.mark.integration
def test_batched_and_one_at_a_time_fits_agree() -> None:
    spec = small(seq_len=4, ensemble_size=3, n_min=2, n_max=6, alpha=1.1)
    batched, rep_b = fit("touchdowns", spec, n_pairs=80, group_size=3)
    single, rep_s = fit("touchdowns", spec, n_pairs=80, group_size=1)
    assert (rep_b.mode, rep_s.mode) == ("batched", "sequential")
    assert [m.epochs for m in rep_b.members] == [m.epochs for m in rep_s.members]
    for b, s in zip(rep_b.members, rep_s.members, strict=True):
        np.testing.assert_allclose(b.val_history, s.val_history, rtol=1e-3, atol=1e-4)
        np.testing.assert_allclose(b.train_history, s.train_history, rtol=1e-3, atol=1e-4)
    assert rep_b.kept == rep_s.kept
    feats, _ = held_out("touchdowns", n=20)
    torch.testing.assert_close(batched.segment_rewards(feats), single.segment_rewards(feats),
                               rtol=1e-3, atol=1e-3)


@pytest.mark.integration
def test_dropped_and_tied_labels() -> None:
    pairs = labelled_pairs(60, kind="markovian", seed=7)
    pairs.label[:6] = np.nan
    pairs.label[6:12] = 0.5
    spec = small(ensemble_size=2, keep=1, n_min=1, n_max=3)
    _, report = fit_ensemble(LAYOUT.assemble(pairs.segments), pairs.label, spec)
    assert report.n_train + report.n_val == 54
    bad = pairs.label.copy()
    bad[20] = 0.7
    with pytest.raises(ValueError, match="0, 0.5 or 1"):
        fit_ensemble(LAYOUT.assemble(pairs.segments), bad, spec)


@pytest.mark.integration
def test_reward_offset_moves_r_p_by_a_constant_the_preferences_do_not_see(tmp_path) -> None:
    from lapp_cli.predictor import PreferenceReward

    pairs = labelled_pairs(80, kind="touchdowns", seed=3)
    data = torch.as_tensor(LAYOUT.assemble(pairs.segments)).flatten(0, 1)  # every labelled segment
    feats = torch.as_tensor(held_out("touchdowns", n=20)[0])
    fits = {rule: fit("touchdowns", small(seq_len=4, n_min=2, n_max=6, reward_offset=rule), n_pairs=80, seed=3,
                     committee=True)
            for rule in ("fit", "zero_mean", "zero_min")}
    raw = fits["fit"][0]
    assert raw.offset == 0.0
    for rule in ("zero_mean", "zero_min"):
        shifted = fits[rule][0]
        on_data = shifted.segment_rewards(data)
        if rule == "zero_mean":
            assert abs(float(on_data.double().mean())) < 1e-5
        else:
            assert float(on_data.min()) == pytest.approx(0.0, abs=1e-6) and bool((on_data >= -1e-6).all())
        assert shifted.offset != 0.0
        assert shifted.committee is not None and shifted.committee.offset == shifted.offset
        # the same members: every step moved by the one constant, so every return difference is kept
        torch.testing.assert_close(shifted.segment_rewards(feats), raw.segment_rewards(feats) - shifted.offset)
        assert fits[rule][1].val_accuracy == fits["fit"][1].val_accuracy
        # the rollout's paths and a reloaded file apply it too
        stream, loaded = shifted.stream(len(feats)), PreferenceReward.load(shifted.save(tmp_path / rule))
        assert loaded.offset == shifted.offset
        for t in range(feats.shape[1]):
            expected = shifted.segment_rewards(feats)[:, t]
            torch.testing.assert_close(stream.step(feats[:, t]), expected, rtol=1e-4, atol=1e-4)
            torch.testing.assert_close(loaded(feats[:, max(0, t - 3):t + 1]), expected, rtol=1e-4, atol=1e-4)


@pytest.mark.unit
def test_noisy_bradley_terry_loss() -> None:
    d = torch.tensor([[[3.0, 0.0], [0.0, 3.0], [1.0, 1.0], [50.0, -50.0]]])
    y = torch.tensor([[0.0, 0.0, 0.5, 1.0]])
    plain = torch.nn.functional.binary_cross_entropy_with_logits(d[..., 1] - d[..., 0], y)
    assert torch.allclose(preference_loss(d, y, 0.0), plain)
    noisy = preference_loss(d[:, 3:], y[:, 3:], 0.15)  # confidently wrong: bounded by the noise floor
    assert torch.allclose(noisy, torch.tensor(-math.log(0.075)), atol=1e-4)
    tie = torch.zeros(1, 1, 2, requires_grad=True)
    preference_loss(tie, torch.tensor([[0.5]]), 0.15).sum().backward()
    assert tie.grad.abs().max() < 1e-7  # a tie is best explained by equal returns

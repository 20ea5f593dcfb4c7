"""Active pair selection and the query plan: the rules on an ensemble whose disagreement is known, the
committee a fit keeps, the plan's decay, stop and restart."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lapp_cli.pairs import PairSet
from lapp_cli.predictor import PreferenceReward, fit_pairs
from lapp_cli.predictor.features import FeatureLayout
from lapp_cli.predictor.networks import NetConfig
from lapp_cli.predictor.queries import QueryPlan, choose, pair_probabilities, planned_pairs, select_queries
from lapp_cli.spec import SpecError
from lapp_cli.spec.models import QuerySpec
from lapp_cli.state import schema_for
from lapp_cli.validate import load_task
from tests.conftest import TASKS, saved_pairs

SPEC = load_task(TASKS / "plane.toml")
LAYOUT = FeatureLayout.from_spec(SPEC.state, SPEC.observation, schema_for("go2"))
AGREED, DISPUTED = 1, 4  # feature columns: base_lin_vel x, base_ang_vel roll
T = 24


def linear_committee(agreed: list[float], disputed: list[float]) -> PreferenceReward:
    """Members whose step reward is w_a * x[AGREED] + w_d * x[DISPUTED]: known preferences per pair."""
    members = len(agreed)
    w = torch.zeros(members, LAYOUT.dim, 1)
    w[:, AGREED, 0], w[:, DISPUTED, 0] = torch.tensor(agreed), torch.tensor(disputed)
    config = NetConfig("mlp", LAYOUT.dim, mlp_hidden=())
    return PreferenceReward(config, {"mlp0.w": w, "mlp0.b": torch.zeros(members, 1, 1)},
                            torch.zeros(LAYOUT.dim), torch.ones(LAYOUT.dim), LAYOUT)


def pairs_of_kinds(kinds: list[str]) -> PairSet:
    """One pair per kind: segment 1 ahead on the agreed feature, on the disputed one, or the same."""
    segs = {e.name: np.zeros((len(kinds), 2, T, *e.shape), dtype=np.float32) for e in LAYOUT.entries}
    for i, kind in enumerate(kinds):
        if kind == "agreed":
            segs["base_lin_vel"][i, 1, :, 0] = 0.1
        elif kind == "disputed":
            segs["base_ang_vel"][i, 1, :, 0] = 0.1
    return PairSet.new(segs)


KINDS = ["agreed", "same", "disputed", "agreed", "same", "disputed", "agreed", "same", "disputed"]
# every member prefers the agreed pairs' segment 1; on the disputed pairs one member is indifferent and
# two prefer segment 1; the same pairs are a coin flip for all
COMMITTEE = linear_committee([2.0, 2.0, 2.0], [0.0, 2.0, 2.0])


@pytest.mark.unit
def test_member_probabilities_follow_the_members_returns() -> None:
    probs = pair_probabilities(COMMITTEE, pairs_of_kinds(KINDS))
    sure = 1 / (1 + math.exp(-2.0 * 0.1 * T))
    expected = {"agreed": [sure] * 3, "same": [0.5] * 3, "disputed": [0.5, sure, sure]}
    np.testing.assert_allclose(probs, np.array([expected[k] for k in KINDS]).T, atol=1e-6)


@pytest.mark.unit
@pytest.mark.parametrize(("rule", "picked"), [("disagreement", "disputed"), ("entropy", "same")])
def test_each_rule_asks_about_the_pairs_its_score_names(rule: str, picked: str) -> None:
    queries = QuerySpec(rule=rule, candidates=3)
    chosen, spread = select_queries(pairs_of_kinds(KINDS), 3, queries, COMMITTEE, np.random.default_rng(0))
    assert [KINDS[i] for i in chosen] == [picked] * 3
    assert spread == pytest.approx(np.std([0.5, 0.9918, 0.9918]) / 3, abs=1e-3)  # the disputed third's spread


@pytest.mark.unit
def test_uniform_picks_at_random_and_a_uniform_share_mixes_in() -> None:
    pairs = pairs_of_kinds(KINDS * 20)
    picks = [select_queries(pairs, 9, QuerySpec(rule="uniform"), COMMITTEE, np.random.default_rng(s))[0]
             for s in range(30)]
    counts = {k: sum(KINDS[i % 9] == k for p in picks for i in p) for k in set(KINDS)}
    assert all(60 <= c <= 120 for c in counts.values()), counts  # 90 each expected
    mixed, _ = select_queries(pairs, 10, QuerySpec(rule="disagreement", uniform_share=0.3), COMMITTEE,
                              np.random.default_rng(1))
    kinds = [KINDS[i % 9] for i in mixed]
    assert len(mixed) == 10 == len(set(mixed.tolist())) and kinds.count("disputed") >= 7
    assert list(mixed) == sorted(mixed)  # sampling order is kept
    assert list(choose(np.array([0.1, 0.9, 0.5]), 5, 0.0, np.random.default_rng(0))) == [0, 1, 2]


@pytest.mark.unit
def test_without_a_fitted_predictor_the_choice_is_uniform() -> None:
    chosen, spread = select_queries(pairs_of_kinds(KINDS), 4, QuerySpec(rule="disagreement"), None,
                                    np.random.default_rng(0))
    assert len(chosen) == 4 and spread is None


def fit(rule: str, folder: Path) -> PreferenceReward:
    spec = load_task(TASKS / "plane.toml", ["preference.ensemble_size=4", "preference.keep=2",
                                            "preference.layers=1", "preference.embed_dim=8", "preference.heads=2",
                                            "preference.n_min=1", "preference.n_max=2",
                                            f"preference.queries.rule={rule!r}"])
    pairs = PairSet.load(saved_pairs(folder / f"pairs_{rule}.npz", n=40))
    pairs.label = np.tile(np.array([0.0, 1.0], dtype=np.float32), 20)
    model, _ = fit_pairs(pairs, spec.preference, spec.state, spec.observation, schema_for("go2"), seed=0)
    return model


@pytest.mark.integration
def test_a_fit_for_a_query_rule_keeps_every_member_and_its_file_keeps_them(tmp_path: Path) -> None:
    model = fit("disagreement", tmp_path)
    assert model.num_members == 2 and model.committee is not None and model.committee.num_members == 4
    kept = model.report.kept
    for name, value in model.params.items():  # the kept members are the committee's rows of the same name
        torch.testing.assert_close(value, model.committee.params[name][kept])
    back = PreferenceReward.load(model.save(tmp_path / "p"))
    assert back.committee is not None and back.voters.num_members == 4
    for name, value in model.committee.params.items():
        torch.testing.assert_close(back.committee.params[name], value)
    plain = fit("uniform", tmp_path)  # today's default writes today's file: the kept members only
    assert plain.committee is None and plain.voters is plain
    assert PreferenceReward.load(plain.save(tmp_path / "u")).committee is None


@pytest.mark.unit
def test_the_plan_decays_stops_when_stable_and_asks_again_on_disagreement() -> None:
    pref = load_task(TASKS / "plane.toml", ["preference.queries.decay=0.5",
                                            "preference.queries.min_pairs_per_iteration=2",
                                            "preference.queries.stop_after_stable=2"]).preference
    q, plan = pref.queries, QueryPlan()
    assert [plan.pairs_per_iteration(pref)] == [10]
    # round 1: members disagree; 2: accuracy jumped; 3 and 4: steady and agreeing -> stop after 2 such rounds
    for accuracy, spread, asking, per_iteration in [(0.80, 0.20, True, 5), (0.85, 0.01, True, 2),
                                                    (0.86, 0.02, True, 2), (0.865, 0.01, False, 0)]:
        plan.observe(spread)
        plan.end_round(q, accuracy)
        assert (plan.asking, plan.pairs_per_iteration(pref)) == (asking, per_iteration), accuracy
    assert plan.stable_rounds == 2
    assert not plan.probe(q, 0.01) and not plan.asking  # still agreeing: no questions
    assert plan.probe(q, 0.2) and plan.pairs_per_iteration(pref) == 2  # asking again, at the decayed rate
    again = QueryPlan.from_state(plan.to_state())
    assert again == plan
    with pytest.raises(TypeError):
        QueryPlan.from_state({"asking": "yes"})
    # the bill's schedule: 300 initial, then 20 iterations per round at 10, 5, 2, 2, ...
    assert planned_pairs(pref, 100) == 300 + 20 * (10 + 5 + 2 + 2 + 2)


@pytest.mark.unit
def test_an_unknown_query_rule_is_a_spec_error_naming_the_key() -> None:
    with pytest.raises(SpecError) as err:
        load_task(TASKS / "plane.toml", ["preference.queries.rule='disagrement'"])
    (problem,) = err.value.problems
    assert problem.key == "preference.queries.rule" and "disagreement" in problem.message

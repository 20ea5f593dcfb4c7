"""The scripted teachers (criteria from the task TOMLs) and their noise models."""

from __future__ import annotations

import numpy as np
import pytest

from lapp_cli.labels import LabelContext, make_labeller
from lapp_cli.labels.scripted import ScriptedLabeller, ScriptedTeacher
from lapp_cli.metrics.library import compute
from lapp_cli.pairs import PairSet
from lapp_cli.spec.models import CriterionSpec, TeacherSpec
from lapp_cli.validate import load_task
from tests.conftest import TASKS
from tests.labels.conftest import DT, T, tracking_pairs

pytestmark = pytest.mark.unit




# --- constructed segments -------------------------------------------------------------------------------


def walk(n: int, *, vx: float = 1.0, command: float = 1.0, contacts: np.ndarray | None = None,
         pitch: np.ndarray | None = None, height: float | np.ndarray = 0.34, upright: bool = True
         ) -> dict[str, np.ndarray]:
    """n identical segments (n, T, ...) of a robot walking with the given features."""
    if contacts is None:
        contacts = trot(8)
    p = np.zeros(T) if pitch is None else pitch
    gravity = np.stack([np.sin(p), np.zeros(T), -np.cos(p)], axis=-1) if upright else \
        np.tile([0.0, 1.0, 0.0], (T, 1))  # lying on its side
    seg = {
        "command": np.tile([command, 0.0, 0.0], (T, 1)),
        "base_lin_vel": np.tile([0.0, 0.0, 0.0], (T, 1)) + np.array([vx, 0, 0]) * np.ones((T, 1)),
        "base_ang_vel": np.zeros((T, 3)),
        "base_height": np.broadcast_to(np.asarray(height, dtype=float), (T,))[:, None],
        "base_rpy": np.stack([np.zeros(T), np.clip(p, -1.5, 1.5), np.zeros(T)], axis=-1),
        "projected_gravity": gravity,
        "base_pitch_unwrapped": p[:, None],
        "feet_contacts": contacts,
        "feet_slip_speed": np.zeros((T, 4)),
    }
    return {k: np.repeat(np.asarray(v, dtype=np.float32)[None], n, axis=0) for k, v in seg.items()}


def pattern(period: int, groups: tuple[tuple[int, ...], tuple[int, ...]]) -> np.ndarray:
    """Contacts alternating every period/2 steps between two groups of feet."""
    c = np.zeros((T, 4))
    half = period // 2
    for t in range(T):
        c[t, list(groups[(t // half) % 2])] = 1
    return c


def trot(period: int) -> np.ndarray:
    return pattern(period, ((0, 3), (1, 2)))


def bound(period: int) -> np.ndarray:
    return pattern(period, ((0, 1), (2, 3)))


def pairs_of(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> PairSet:
    return PairSet.new({k: np.stack([a[k], b[k]], axis=1) for k in a}, meta={"dt": DT})


def labels_for(task: str, a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> np.ndarray:
    spec = load_task(TASKS / f"{task}.toml")
    batch = make_labeller(spec).label(pairs_of(a, b))
    return batch.label


def test_bounding_prefers_synchronised_front_and_rear_feet_over_a_trot() -> None:
    y = labels_for("bounding", walk(3, contacts=trot(8)), walk(3, contacts=bound(8)))
    assert y.tolist() == [1.0] * 3
    y = labels_for("bounding", walk(1, contacts=bound(8)), walk(1, contacts=trot(8)))
    assert y.tolist() == [0.0]


def test_gated_terms_count_only_once_the_gate_is_open() -> None:
    crit = [CriterionSpec(metric="upright", weight=4.0),
            CriterionSpec(metric="sync_error", weight=-1.5, gate="upright", gate_min=0.9)]
    fallen_bound, upright_trot = walk(1, contacts=bound(8), upright=False), walk(1, contacts=trot(8))
    scores = ScriptedTeacher(TeacherSpec(criteria=crit), DT).pair_scores(pairs_of(fallen_bound, upright_trot))
    assert scores.tolist() == [[0.0, 4.0 - 1.5 * 2.0]]  # the fallen robot's sync term does not count
    closed = [crit[0], crit[1].model_copy(update={"gate_fallback": 2.0})]  # a closed gate costs the worst value
    scores = ScriptedTeacher(TeacherSpec(criteria=closed), DT).pair_scores(pairs_of(fallen_bound, upright_trot))
    assert scores.tolist() == [[-3.0, 1.0]]


def test_cadence_high_prefers_more_touchdowns_and_cadence_low_fewer() -> None:
    quick, slow = walk(2, contacts=trot(4)), walk(2, contacts=trot(16))
    assert labels_for("cadence_high", quick, slow).tolist() == [0.0, 0.0]
    assert labels_for("cadence_low", quick, slow).tolist() == [1.0, 1.0]


def test_the_gait_teachers_prefer_walking_as_commanded_over_standing_or_stepping_in_place() -> None:
    # each prompt judges the gait "when both walk near the command": all feet down is a perfect sync error and
    # a zero cadence, and stepping in place a high cadence, yet neither moves as commanded
    standing = walk(1, vx=0.0, command=1.5, contacts=np.ones((T, 4)))
    in_place = walk(1, vx=0.0, command=1.5, contacts=trot(4))
    assert labels_for("bounding", standing, walk(1, vx=1.5, command=1.5, contacts=trot(8))).tolist() == [1.0]
    assert labels_for("cadence_low", standing, walk(1, vx=1.5, command=1.5, contacts=trot(8))).tolist() == [1.0]
    assert labels_for("cadence_high", in_place, walk(1, vx=1.5, command=1.5, contacts=trot(16))).tolist() == [1.0]
    # the gate is the share of steps within 0.3 m/s of the command
    half = walk(1, vx=1.5, command=1.5)
    half["base_lin_vel"][0, : T // 2, 0] = 1.1
    assert compute("on_command", half, DT).tolist() == [0.5]


def test_plane_prefers_the_segment_that_tracks_the_command() -> None:
    y = labels_for("plane", walk(2, vx=0.6, command=1.5), walk(2, vx=1.45, command=1.5))
    assert y.tolist() == [1.0, 1.0]


def test_backflip_prefers_more_backward_rotation() -> None:
    half_turn = np.linspace(0, -np.pi, T)
    nod = np.linspace(0, -0.5, T)
    forward = np.linspace(0, 0.8, T)
    y = labels_for("backflip", walk(1, pitch=nod), walk(1, pitch=half_turn))
    assert y.tolist() == [1.0]
    y = labels_for("backflip", walk(1, pitch=nod), walk(1, pitch=forward))
    assert y.tolist() == [0.0]


# --- noise models -------------------------------------------------------------------------------------


def teacher(**noise: float) -> ScriptedTeacher:
    spec = TeacherSpec(criteria=[CriterionSpec(metric="velocity_error", weight=-1.0)], **noise)
    return ScriptedTeacher(spec, DT, seed=11)


def test_hard_teacher_always_prefers_the_higher_score() -> None:
    pairs, diff = tracking_pairs(500)
    label = teacher().preferences(pairs)
    np.testing.assert_array_equal(label, (diff > 0).astype(int))


def test_mistake_teacher_flips_epsilon_of_the_labels() -> None:
    pairs, diff = tracking_pairs(6000)
    label = teacher(epsilon=0.2).preferences(pairs)
    flipped = (label != (diff > 0)).mean()
    assert abs(flipped - 0.2) < 0.02


def test_stochastic_teacher_follows_bradley_terry() -> None:
    pairs, diff = tracking_pairs(6000)
    for beta in (1.0, 5.0):
        label = teacher(beta=beta).preferences(pairs)
        expected = 1 / (1 + np.exp(-beta * diff))
        assert abs(label.mean() - expected.mean()) < 0.02
        near = np.abs(diff) < 0.1  # near-ties are close to coin flips
        assert abs(label[near].mean() - expected[near].mean()) < 0.06
    sharp = teacher(beta=500.0).preferences(pairs)
    assert (sharp == (diff > 0)).mean() > 0.99


def test_equal_and_skip_teachers() -> None:
    pairs, diff = tracking_pairs(2000)
    label = teacher(equal=0.1).preferences(pairs)
    np.testing.assert_array_equal(label == 2, np.abs(diff) < 0.1)
    scores = teacher().pair_scores(pairs)
    label = teacher(skip=-0.5).preferences(pairs)
    np.testing.assert_array_equal(label == 3, scores.max(axis=1) < -0.5)
    assert 0.1 < (label == 3).mean() < 0.4


def test_myopic_teacher_weighs_recent_steps_more() -> None:
    n = 1
    early_good = {"command": np.zeros((n, T, 3)), "base_lin_vel": np.zeros((n, T, 3))}
    late_good = {"command": np.zeros((n, T, 3)), "base_lin_vel": np.zeros((n, T, 3))}
    early_good["base_lin_vel"][:, T // 2:, 0] = 1.0  # error in the second half
    late_good["base_lin_vel"][:, : T // 2, 0] = 1.0  # error in the first half
    pairs = pairs_of(early_good, late_good)
    full = teacher().pair_scores(pairs)
    assert full[0, 0] == pytest.approx(full[0, 1]) == pytest.approx(-0.5)
    myopic = teacher(gamma=0.9).pair_scores(pairs)
    assert myopic[0, 1] > myopic[0, 0]
    assert teacher(gamma=0.9).preferences(pairs).tolist() == [1]


def test_scripted_labeller_counts_seeds_and_drops_incomparable() -> None:
    spec = load_task(TASKS / "plane.toml")
    spec.teacher = TeacherSpec(criteria=[CriterionSpec(metric="velocity_error", weight=-1.0)], epsilon=0.3,
                               skip=-0.8)
    pairs, _ = tracking_pairs(300, seed=2)
    seen: list[tuple[int, int]] = []
    a = ScriptedLabeller(spec).label(pairs, LabelContext(progress=lambda d, t: seen.append((d, t))))
    b = ScriptedLabeller(spec).label(pairs)
    np.testing.assert_array_equal(a.label, b.label)  # seeded
    assert seen == [(300, 300)]
    assert a.votes.sum(axis=1).tolist() == [1] * 300
    assert sum(a.counts.final) == 300 and a.counts.final[3] == int(np.isnan(a.label).sum()) == a.counts.dropped
    assert a.counts.final[3] > 0
    assert ScriptedLabeller(spec, seed=99).label(pairs).label.tolist() != a.label.tolist()
    with pytest.raises(ValueError, match="teacher.criteria"):
        ScriptedTeacher(TeacherSpec(), DT)

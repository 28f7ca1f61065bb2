"""The pairs a study shows outside the learning (``core.checks``) and the study's randomisation
(``app.studies.plan.assign_condition``, ``check_positions``): known answers, reproducibility, balance."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from app.domains import get_domain
from app.studies.plan import assign_condition, check_positions
from core.checks import (
    CHECK_KINDS,
    INSTRUCTED_CHOICES,
    attention_check,
    check_kind,
    default_check_kinds,
    instruction,
    practice_pair,
)
from core.domains import builtin_domain
from core.model import LearnerConfig
from core.rollout import trajectory_returns


@pytest.mark.parametrize("name", ["mountain_car", "cart_pole", "acrobot"])
def test_target_against_uniform_puts_the_target_on_the_expected_side(name: str) -> None:
    d = builtin_domain(name)
    config = LearnerConfig.for_domain(d)
    sides = Counter()
    for seed in range(12):
        pair = attention_check(d, config, "target_vs_uniform", np.random.default_rng(seed))
        q, side = pair.query, "AB".index(pair.expected)
        sides[pair.expected] += 1
        assert np.array_equal(q.thetas[side], d.target_theta)
        assert np.array_equal(q.thetas[1 - side], np.zeros(d.theta_shape))
        assert np.array_equal(q.states[:, 0], np.stack([q.start, q.start]))
        r = trajectory_returns(d, q.states, q.actions)
        assert r[side] >= r[1 - side]  # the start with the largest margin: never negative
        again = attention_check(d, config, "target_vs_uniform", np.random.default_rng(seed))
        assert np.array_equal(again.query.states, q.states) and again.expected == pair.expected
    assert set(sides) == {"A", "B"}  # the target's side is drawn


def test_cart_pole_checks_show_the_pole_kept_up_against_one_that_falls() -> None:
    d = builtin_domain("cart_pole")
    pair = attention_check(d, LearnerConfig.for_domain(d), "target_vs_uniform",
                           np.random.default_rng(0))
    r = trajectory_returns(d, pair.query.states, pair.query.actions)
    side = "AB".index(pair.expected)
    assert r[side] > r[1 - side] + 10  # a clear margin over K = 20 steps, not a near tie


def test_identical_checks_and_practice_pairs() -> None:
    d = builtin_domain("acrobot")
    config = LearnerConfig.for_domain(d)
    same = attention_check(d, config, "identical", np.random.default_rng(1))
    assert same.expected == "equal" and same.kind == "identical"
    assert np.array_equal(same.query.states[0], same.query.states[1])
    assert np.array_equal(same.query.actions[0], same.query.actions[1])
    practice = practice_pair(d, config, np.random.default_rng(2))
    assert practice.expected is None and practice.kind == "practice"
    assert practice.query.states.shape == (2, d.K + 1, d.state_dim)
    assert not np.array_equal(practice.query.thetas[0], practice.query.thetas[1])
    assert [check_kind(i) for i in range(4)] == list(CHECK_KINDS[:2]) * 2
    assert [check_kind(i, CHECK_KINDS) for i in range(4)] == list(CHECK_KINDS) + [CHECK_KINDS[0]]
    with pytest.raises(ValueError, match="unknown check kind"):
        attention_check(d, config, "trick", np.random.default_rng(0))


def test_instructed_items_ask_for_each_answer_and_checks_need_no_target() -> None:
    """An instructed-response item is a practice pair and an answer to give, drawn from A, B and
    "equal"; it and the identical check are made on a domain without a target policy (a
    Gymnasium task without target weights), where a target-vs-uniform check is refused."""
    d = builtin_domain("acrobot")
    config = LearnerConfig.for_domain(d)
    asked = Counter()
    for seed in range(30):
        item = attention_check(d, config, "instructed", np.random.default_rng(seed))
        assert item.kind == "instructed" and item.expected in INSTRUCTED_CHOICES
        assert not np.array_equal(item.query.thetas[0], item.query.thetas[1])
        asked[item.expected] += 1
        again = attention_check(d, config, "instructed", np.random.default_rng(seed))
        assert again.expected == item.expected
    assert set(asked) == set(INSTRUCTED_CHOICES)
    assert "\u201cCan't tell\u201d" in instruction("equal")
    assert default_check_kinds(True) == ("target_vs_uniform", "identical")
    assert default_check_kinds(False) == ("identical",)
    gym = get_domain("gymnasium:Acrobot-v1")
    assert not gym.has_target
    cfg = LearnerConfig.for_domain(gym)
    same = attention_check(gym, cfg, "identical", np.random.default_rng(0))
    assert same.expected == "equal" and np.array_equal(same.query.states[0], same.query.states[1])
    assert attention_check(gym, cfg, "instructed", np.random.default_rng(0)).expected in "ABequal"
    with pytest.raises(ValueError, match="needs the domain's target policy"):
        attention_check(gym, cfg, "target_vs_uniform", np.random.default_rng(0))


def test_assignment_fills_the_least_filled_and_breaks_ties_at_random() -> None:
    rng = np.random.default_rng(0)
    assert assign_condition([3, 1, 2], 10, rng) == 1
    assert assign_condition([5, 5], 5, rng) is None
    ties = Counter(assign_condition([2, 4, 2, 2], 10, rng) for _ in range(3000))
    assert set(ties) == {0, 2, 3}
    assert all(abs(n - 1000) < 100 for n in ties.values()), ties  # ~1/3 each (±3 s.d.)
    # a whole enrolment: after each full round every condition has the same number
    counts = [0, 0, 0]
    for i in range(30):
        counts[assign_condition(counts, 10, rng)] += 1
        if i % 3 == 2:
            assert len(set(counts)) == 1


def test_check_positions() -> None:
    rng = np.random.default_rng(0)
    assert check_positions(30, 0.0, rng) == []
    for rate, m, n in ((0.1, 30, 3), (0.01, 30, 1), (0.5, 4, 2), (1.0, 5, 4), (0.3, 1, 1)):
        places = check_positions(m, rate, rng)
        assert len(places) == n and places == sorted(set(places))
        assert all((1 if m > 1 else 0) <= p <= max(0, m - 1) for p in places)

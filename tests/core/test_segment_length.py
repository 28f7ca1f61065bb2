"""A session's query length K (``LearnerConfig.segment_length``, ``Domain.with_segment_length``):
a view of a domain with another K differs in K alone, runs of the selectors and checks are K
steps long, the outcome model's reward basis scale is measured again at the new K, and a K
outside the domain's range is refused naming the value and the range."""

from __future__ import annotations

import numpy as np
import pytest

from core.checks import attention_check, practice_pair
from core.domains import BUILTIN_DOMAINS, builtin_domain
from core.expert import AutomatedExpert
from core.model import SETTING_RANGES, LearnerConfig
from core.outcome import measure_contrast_scale
from core.protocol import automated_session

SMALL = dict(n_particles=4, smc_moves=1, smc_rollouts=2, n_candidates=3, qbd_rollouts=2,
             expert_rollouts=4, eval_episodes=2)


@pytest.mark.parametrize("name", BUILTIN_DOMAINS)
def test_every_domain_allows_its_own_K_and_one_step(name: str) -> None:
    d = builtin_domain(name)
    low, high = d.K_range
    assert low == 1 and low <= d.K <= high <= d.T
    assert d.with_segment_length(0) is d and d.with_segment_length(d.K) is d
    v = d.with_segment_length(1)
    assert (v.K, d.K) == (1, type(d).K) and type(v) is type(d)


def test_a_view_differs_from_its_domain_in_K_alone() -> None:
    d = builtin_domain("cart_pole")
    v = d.with_segment_length(7)
    assert v.K == 7 and d.K == 20 and v.T == d.T and v.K_range == d.K_range
    # P̂0, the features and their scales are the domain's
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    s = d.sample_query_start(16, rng_a)
    np.testing.assert_array_equal(s, v.sample_query_start(16, rng_b))
    np.testing.assert_array_equal(d.features(s), v.features(s))
    np.testing.assert_array_equal(d.feature_scale, v.feature_scale)
    np.testing.assert_array_equal(d.state_scale, v.state_scale)
    # a view of the view, back at the domain's own K, is the domain's again
    back = v.with_segment_length(20)
    assert back.K == 20
    np.testing.assert_array_equal(back.reward_basis_scale, d.declared_reward_basis_scale)


def test_a_view_measures_its_reward_basis_scale_at_its_own_K() -> None:
    """The built-in scales are measurements at the domain's own K; over 5 steps the partial
    returns of two runs differ less, and the view's scale is the measurement at K = 5."""
    d = builtin_domain("cart_pole")
    v = d.with_segment_length(5)
    np.testing.assert_array_equal(v.reward_basis_scale, measure_contrast_scale(v))
    np.testing.assert_array_equal(d.reward_basis_scale, d.declared_reward_basis_scale)
    # the position and angle terms (0, 2) spread less over 5 steps than over 20
    assert np.all(v.reward_basis_scale[[0, 2]] < 0.6 * d.reward_basis_scale[[0, 2]])


@pytest.mark.parametrize(("name", "k", "shown"), [("cart_pole", 501, "1..500"),
                                                  ("bicycle", 1000, "1..999"),
                                                  ("mountain_car", -3, "1..500")])
def test_a_K_outside_the_domains_range_is_refused_naming_both(name: str, k: int,
                                                              shown: str) -> None:
    d = builtin_domain(name)
    with pytest.raises(ValueError, match=f"segment_length {k} is outside the range {shown}"):
        d.with_segment_length(k)
    with pytest.raises(ValueError, match=f"segment_length {k} .*{shown} .*{name}"):
        LearnerConfig.for_domain(d, segment_length=k)
    with pytest.raises(ValueError, match="integer"):
        d.with_segment_length(2.5)  # type: ignore[arg-type]


def test_the_setting_has_a_range_and_defaults_to_the_domains_own() -> None:
    assert LearnerConfig().segment_length == 0 and SETTING_RANGES["segment_length"][0] == 0
    d = builtin_domain("mountain_car")
    assert LearnerConfig().domain_view(d) is d
    assert LearnerConfig(segment_length=4).domain_view(d).K == 4


def test_an_automated_session_poses_K_step_queries_and_the_expert_answers_them() -> None:
    d = builtin_domain("mountain_car")
    config = LearnerConfig.for_domain(d, segment_length=4, **SMALL)
    v = config.domain_view(d)
    seen = []
    for _, _, query, choice in automated_session(v, config, "qbd", 0, 3, AutomatedExpert(v, config)):
        if query is not None:
            seen.append((query.states.shape, query.actions.shape, choice))
    assert [s[:2] for s in seen] == [((2, 5, 2), (2, 4))] * 3
    assert all(c in ("A", "B", "equal") for *_, c in seen)


def test_practice_pairs_and_attention_checks_have_the_views_K() -> None:
    d = builtin_domain("cart_pole").with_segment_length(9)
    config = LearnerConfig.for_domain(d)
    rng = np.random.default_rng(0)
    assert practice_pair(d, config, rng).query.states.shape == (2, 10, 4)
    check = attention_check(d, config, "target_vs_uniform", rng)
    assert check.query.actions.shape == (2, 9)


def test_the_defaults_follow_the_chosen_K() -> None:
    """Bicycle's long-query defaults (the mode search, the tempered probit) are for K >= 100;
    a Bicycle session of 50-step queries gets the short-query ones, and the cost estimates
    count its steps."""
    b = builtin_domain("bicycle")
    long, short = LearnerConfig.for_domain(b), LearnerConfig.for_domain(b, segment_length=50)
    assert long.mode_search and long.noise_scale == 5.0
    assert not short.mode_search and short.noise_scale == 1.0 and short.segment_length == 50
    m = builtin_domain("mountain_car")
    one, two = (LearnerConfig.for_domain(m, segment_length=k, **SMALL) for k in (30, 60))
    assert two.step_work(m, 5)["the expert's answer"] == \
        2 * one.step_work(m, 5)["the expert's answer"]
    assert two.array_sizes(m, 5)["the expert's rollouts"] == 4 * 61 * 2  # (K + 1) S each

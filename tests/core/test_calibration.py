"""Simulation-based calibration's arithmetic (core/calibration.py) against closed forms."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import norm

from core.calibration import (
    default_bins,
    identified_differences,
    rank_coverage,
    rank_histogram,
    ranks,
    uniformity_chi2,
)


def test_identified_differences_are_each_action_minus_the_first():
    theta = np.arange(2 * 3 * 4, dtype=float).reshape(2, 3, 4)  # (n, A, F)
    d = identified_differences(theta)
    assert d.shape == (2, 8)
    np.testing.assert_array_equal(d[1], np.concatenate([theta[1, 1] - theta[1, 0],
                                                        theta[1, 2] - theta[1, 0]]))
    # adding one vector to every action's weights (the same softmax policy) changes nothing
    np.testing.assert_array_equal(identified_differences(theta + np.ones(4)), d)
    assert identified_differences(theta[0]).shape == (8,)
    with pytest.raises(ValueError):
        identified_differences(np.zeros(3))


def test_ranks_count_draws_below_and_split_ties():
    draws = np.array([[0.0, 5.0], [1.0, 5.0], [2.0, 5.0], [3.0, 5.0]])
    np.testing.assert_array_equal(ranks(draws, np.array([1.5, 9.0])), [2, 4])
    np.testing.assert_array_equal(ranks(draws, np.array([-1.0, 0.0])), [0, 0])
    # four draws equal to the truth: Binomial(4, 1/2) of them count as below
    tied = [ranks(draws[:, 1:], np.array([5.0]), np.random.default_rng(s))[0] for s in range(400)]
    assert np.mean(tied) == pytest.approx(2.0, abs=0.15)
    assert set(tied) <= {0, 1, 2, 3, 4}
    with pytest.raises(ValueError):
        ranks(draws, np.zeros(3))


@pytest.mark.parametrize("n_draws", [1, 3, 9, 47, 48, 191])
@pytest.mark.parametrize("level", [0.5, 0.9, 0.37])
def test_uniform_ranks_cover_exactly_the_nominal_level(n_draws, level):
    # every rank 0..M once: the exact distribution of a calibrated posterior's ranks
    cover = rank_coverage(np.arange(n_draws + 1), n_draws, level)
    assert cover.mean() == pytest.approx(level, abs=1e-12)
    assert np.all((0 <= cover) & (cover <= 1))


def test_rank_coverage_is_the_share_of_the_rank_cell_inside_the_interval():
    # M = 3: cells [0, .25), [.25, .5), [.5, .75), [.75, 1); the central 50 % is [.25, .75)
    np.testing.assert_allclose(rank_coverage(np.arange(4), 3, 0.5), [0, 1, 1, 0])
    # the central 90 % is [.05, .95): 80 % of the outer cells, all of the inner ones
    np.testing.assert_allclose(rank_coverage(np.arange(4), 3, 0.9), [0.8, 1, 1, 0.8])
    with pytest.raises(ValueError):
        rank_coverage(np.array([4]), 3, 0.5)
    with pytest.raises(ValueError):
        rank_coverage(np.array([1]), 3, 1.0)


def _simulate(posterior_sd: float, n: int = 4000, M: int = 48, seed: int = 0) -> np.ndarray:
    """Ranks of a truth θ ~ N(0, 1) among M draws from N(0, posterior_sd²) (no data: the
    exact posterior is the prior, so posterior_sd = 1 is calibrated)."""
    rng = np.random.default_rng(seed)
    truth = rng.standard_normal(n)
    draws = posterior_sd * rng.standard_normal((n, M))
    return np.array([ranks(draws[i][:, None], truth[i:i + 1])[0] for i in range(n)])


def test_draws_from_the_truths_distribution_give_uniform_ranks_and_nominal_coverage():
    r = _simulate(1.0)
    counts = rank_histogram(r, 48, 7)
    assert counts.sum() == 4000
    assert uniformity_chi2(counts, 48)[1] > 0.01
    # 4000 independent ranks: the standard error of a coverage is at most 0.008
    assert rank_coverage(r, 48, 0.5).mean() == pytest.approx(0.5, abs=0.025)
    assert rank_coverage(r, 48, 0.9).mean() == pytest.approx(0.9, abs=0.015)


def test_a_too_narrow_posterior_gives_u_shaped_ranks_and_the_closed_form_coverage():
    s = 0.5
    r = _simulate(s)
    counts = rank_histogram(r, 48, 7)
    assert counts[0] > 2 * counts[3] and counts[-1] > 2 * counts[3]  # U-shaped
    assert uniformity_chi2(counts, 48)[1] < 1e-6
    # with many draws the central ℓ interval of N(0, s²) covers N(0, 1) with
    # P(|Z| < s z_ℓ) = 2 Φ(s z_ℓ) − 1, z_ℓ = Φ⁻¹((1 + ℓ)/2); 48 draws blur it a little
    for level in (0.5, 0.9):
        exact = 2 * norm.cdf(s * norm.ppf((1 + level) / 2)) - 1
        assert rank_coverage(r, 48, level).mean() == pytest.approx(exact, abs=0.03)
    # and a too-wide one is hump-shaped: the truth rarely in the outer bins
    wide = rank_histogram(_simulate(2.0), 48, 7)
    assert wide[3] > 2 * wide[0] and wide[3] > 2 * wide[-1]


def test_rank_histogram_bins_and_their_default():
    assert default_bins(48) == 7  # 49 ranks, 7 bins of 7
    assert default_bins(31) == 8
    assert default_bins(2) == 3  # three possible ranks, none divides: one bin each
    np.testing.assert_array_equal(rank_histogram(np.arange(49), 48, 7), [7] * 7)
    np.testing.assert_array_equal(rank_histogram(np.array([0, 0, 48]), 48, 7), [2, 0, 0, 0, 0, 0, 1])
    # bins that do not divide M + 1: the χ² expects each bin's share of the ranks
    counts = rank_histogram(np.arange(11), 10, 4)  # 11 ranks in bins of 3, 3, 3, 2
    np.testing.assert_array_equal(counts, [3, 3, 3, 2])
    assert uniformity_chi2(counts, 10)[0] == pytest.approx(0.0)
    with pytest.raises(ValueError):
        rank_histogram(np.array([49]), 48, 7)

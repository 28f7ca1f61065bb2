"""Simulation-based calibration (Talts et al. 2018): the ranks of true values among posterior
draws, the coverage of the draws' central intervals, and the rank histogram.

If the truth is drawn from the prior, the data from the model given the truth, and the M draws
from the exact posterior given the data, the truth and the draws are exchangeable, so the rank
r of the truth among the draws (the number of draws below it) is uniform on 0 … M for every
scalar function of the parameters. A posterior too narrow puts the truth outside its draws
too often: a U-shaped histogram; one too wide: a hump; one shifted: a slope.

**Coverage by ranks.** The truth lies in the draws' central interval of level ℓ when its
randomised probability integral transform u = (r + U) / (M + 1), U ~ Uniform(0, 1), lies in
[(1 − ℓ)/2, (1 + ℓ)/2]. Under calibration u is exactly Uniform(0, 1), so the coverage is ℓ for
any M; :func:`rank_coverage` reports its expectation over U (the share of the rank's cell
[r, r + 1)/(M + 1) inside the interval), so it needs no random numbers. (The interval between
the draws' interpolated empirical quantiles would not do: with M = 48 exchangeable draws it
covers the truth 48 % and 86 % of the time at ℓ = 0.5 and 0.9, not 50 % and 90 %.)

Exchangeability also needs the M draws to be independent given the data: duplicated draws (a
resampled particle set whose moves left copies) make the histogram U-shaped on their own.

Pure functions of arrays; the command that simulates the sessions is :mod:`app.experiments.calibration`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["identified_differences", "ranks", "rank_coverage", "rank_histogram",
           "default_bins", "uniformity_chi2"]


def identified_differences(theta: np.ndarray) -> np.ndarray:
    """θ_a − θ_0 for a = 1 … A−1 and every feature, flattened: ``(..., A, F)`` ->
    ``(..., (A−1)·F)``. A softmax policy is unchanged when the same vector is added to every
    action's weights, so these are the coordinates the answers can identify."""
    theta = np.asarray(theta, dtype=np.float64)
    if theta.ndim < 2:
        raise ValueError(f"theta must be (..., A, F), got shape {theta.shape}")
    diff = theta[..., 1:, :] - theta[..., :1, :]
    return diff.reshape(*theta.shape[:-2], -1)


def ranks(draws: np.ndarray, truth: np.ndarray, rng: np.random.Generator | None = None
          ) -> np.ndarray:
    """Rank of every coordinate of ``truth (C,)`` among ``draws (M, C)`` -> ``(C,)`` int in
    0 … M: the number of draws below it. A draw equal to the truth counts as below with
    probability ½ each (with ``rng``; without, ties count as not below), so ties do not bias
    the ranks."""
    draws, truth = np.asarray(draws, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if draws.ndim != 2 or truth.shape != draws.shape[1:]:
        raise ValueError(f"draws must be (M, C) and truth (C,), got {draws.shape} and "
                         f"{truth.shape}")
    below = (draws < truth).sum(axis=0)
    if rng is not None:
        ties = (draws == truth).sum(axis=0)
        below = below + rng.binomial(ties, 0.5)
    return below.astype(np.int64)


def rank_coverage(ranks: np.ndarray, n_draws: int, level: float) -> np.ndarray:
    """Per rank, the probability that the truth lies in the draws' central interval of
    ``level`` (module doc: the share of the rank's cell [r, r+1)/(M+1) inside
    [(1 − level)/2, (1 + level)/2]) -> an array of ``ranks``' shape in [0, 1]. Its mean over
    many ranks is the coverage; under calibration its expectation is ``level`` exactly."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level must be in (0, 1), got {level!r}")
    r = np.asarray(ranks, dtype=np.float64)
    if n_draws < 1 or np.any((r < 0) | (r > n_draws)):
        raise ValueError(f"ranks must lie in 0 … n_draws = {n_draws}")
    lo, hi = (1.0 - level) / 2.0, (1.0 + level) / 2.0
    cell_lo, cell_hi = r / (n_draws + 1), (r + 1) / (n_draws + 1)
    inside = np.minimum(cell_hi, hi) - np.maximum(cell_lo, lo)
    return np.clip(inside * (n_draws + 1), 0.0, 1.0)


def rank_histogram(ranks: np.ndarray, n_draws: int, bins: int) -> np.ndarray:
    """Counts of ``ranks`` (0 … ``n_draws``) in ``bins`` bins of equal width over the M + 1
    possible ranks -> ``(bins,)`` int. Rank r falls in bin ⌊r · bins / (M + 1)⌋, so when
    ``bins`` divides M + 1 every bin holds the same number of ranks and a calibrated posterior
    fills them equally; otherwise a bin's expected share is its count of ranks / (M + 1)."""
    r = np.asarray(ranks, dtype=np.int64).reshape(-1)
    if bins < 1 or bins > n_draws + 1:
        raise ValueError(f"bins must be in 1 … n_draws + 1 = {n_draws + 1}, got {bins}")
    if np.any((r < 0) | (r > n_draws)):
        raise ValueError(f"ranks must lie in 0 … n_draws = {n_draws}")
    return np.bincount(r * bins // (n_draws + 1), minlength=bins)


def default_bins(n_draws: int) -> int:
    """Bins for M = ``n_draws``: the divisor of M + 1 from 4 to 25 nearest to 10 (every bin then
    holds as many ranks), else 10 (or M + 1 if fewer)."""
    divisors = [b for b in range(4, 26) if (n_draws + 1) % b == 0]
    return min(divisors, key=lambda b: abs(b - 10)) if divisors else min(10, n_draws + 1)


def uniformity_chi2(counts: np.ndarray, n_draws: int) -> tuple[float, float]:
    """Pearson's χ² of ``counts`` (:func:`rank_histogram`'s bins) against uniform ranks, and
    its p-value with ``bins − 1`` degrees of freedom. Pooled coordinates of one replicate are
    not independent, so read the p-value as a guide, not a test."""
    from scipy.stats import chi2

    counts = np.asarray(counts, dtype=np.float64)
    bins = len(counts)
    per_bin = np.bincount(np.arange(n_draws + 1) * bins // (n_draws + 1), minlength=bins)
    expected = counts.sum() * per_bin / (n_draws + 1)
    stat = float(((counts - expected) ** 2 / expected).sum())
    return stat, float(chi2.sf(stat, bins - 1))

"""core.policy against closed forms, finite differences and exact sampling frequencies."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import log_softmax as sp_log_softmax
from scipy.special import softmax as sp_softmax

from core.policy import (
    check_theta,
    log_probs,
    logits,
    probs,
    sample_actions,
    score,
    softmax,
)


def _case(rng: np.random.Generator, n: int = 50, A: int = 3, F: int = 4, scale: float = 1.0):
    return rng.normal(size=(n, F)), scale * rng.normal(size=(A, F))


@pytest.mark.parametrize("A", [1, 2, 3, 5, 40])  # 40 takes the NumPy-reduction path
def test_probs_match_scipy_and_sum_to_one(A: int) -> None:
    phi, theta = _case(np.random.default_rng(0), A=A)
    p = probs(phi, theta)
    assert p.shape == (50, A)
    np.testing.assert_allclose(p, sp_softmax(phi @ theta.T, axis=1), rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(p.sum(axis=1), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        log_probs(phi, theta), sp_log_softmax(phi @ theta.T, axis=1), rtol=1e-12, atol=1e-12
    )


def test_batched_policies_match_one_at_a_time() -> None:
    rng = np.random.default_rng(1)
    phi = rng.normal(size=(4, 30, 5))  # (P, n, F)
    thetas = rng.normal(size=(4, 3, 5))  # (P, A, F)
    p = probs(phi, thetas)
    assert p.shape == (4, 30, 3)
    for i in range(4):
        np.testing.assert_allclose(p[i], probs(phi[i], thetas[i]), rtol=1e-13)


def test_probs_stable_for_huge_logits() -> None:
    rng = np.random.default_rng(2)
    phi, theta = _case(rng, scale=1e4)  # logits of order 1e4: exp would overflow unshifted
    z = logits(phi, theta)
    assert np.abs(z).max() > 1e3
    p = probs(phi, theta)
    lp = log_probs(phi, theta)
    assert np.all(np.isfinite(p)) and np.all(np.isfinite(lp))
    np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-12)
    # against SciPy's stable log-softmax; an unshifted exp would give inf/nan here
    np.testing.assert_allclose(lp, sp_log_softmax(z, axis=1), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(p, np.exp(sp_log_softmax(z, axis=1)), rtol=1e-9, atol=1e-300)
    # the largest logit gets at least half the mass; a far-behind action keeps a finite log π
    # within log A of its logit gap (it does not underflow to -inf)
    rows = np.arange(len(z))
    top = z.argmax(axis=1)
    assert np.all(p[rows, top] >= 0.5)
    gap = z - z[rows, top][:, None]
    far = gap < -100
    assert far.any()
    assert np.all(lp[far] <= gap[far]) and np.all(lp[far] >= gap[far] - np.log(z.shape[1]))


def test_softmax_along_any_axis_and_in_place() -> None:
    z = np.random.default_rng(3).normal(size=(4, 3, 7)) * 50
    for axis in (0, 1, 2, -1):
        np.testing.assert_allclose(softmax(z, axis=axis), sp_softmax(z, axis=axis), rtol=1e-12)
    ref = sp_softmax(z, axis=1)
    out = z.copy()
    assert softmax(out, axis=1, out=out) is out
    np.testing.assert_allclose(out, ref, rtol=1e-12)


def test_score_matches_central_finite_differences_of_log_pi() -> None:
    rng = np.random.default_rng(4)
    n, A, F = 20, 3, 4
    phi, theta = _case(rng, n=n, A=A, F=F)
    actions = rng.integers(0, A, size=n)
    g = score(phi, actions, theta)
    assert g.shape == (n, A, F)
    h = 1e-6
    fd = np.empty_like(g)
    rows = np.arange(n)
    for b in range(A):
        for f in range(F):
            up, down = theta.copy(), theta.copy()
            up[b, f] += h
            down[b, f] -= h
            fd[:, b, f] = (
                log_probs(phi, up)[rows, actions] - log_probs(phi, down)[rows, actions]
            ) / (2 * h)
    np.testing.assert_allclose(g, fd, rtol=0, atol=1e-8)
    # Σ_b ∂/∂θ_b log π = φ (Σ_b 1[a=b] − π_b) = 0
    np.testing.assert_allclose(g.sum(axis=1), 0.0, atol=1e-13)


def test_sampling_frequencies_match_probabilities() -> None:
    # 200 000 draws per row; every frequency must lie within 5 binomial standard errors of its
    # probability (a false alarm has probability < 1e-5 per cell; the seed is fixed anyway).
    p = np.array(
        [
            [0.5, 0.5, 0.0, 0.0, 0.0],
            [0.1, 0.2, 0.3, 0.25, 0.15],
            [0.0, 0.0, 0.0, 0.0, 1.0],
            [0.97, 0.01, 0.01, 0.005, 0.005],
        ]
    )
    n = 200_000
    rng = np.random.default_rng(5)
    draws = sample_actions(np.repeat(p[:, None, :], n, axis=1), rng)  # (4, n)
    assert draws.shape == (4, n) and draws.dtype == np.int64
    freq = np.stack([np.bincount(row, minlength=5) for row in draws]) / n
    tol = 5 * np.sqrt(p * (1 - p) / n)
    assert np.all(np.abs(freq - p) <= tol), (freq, p)
    assert np.all(freq[p == 0] == 0)  # impossible actions are never drawn


def test_sampling_along_the_action_axis_and_edge_sizes() -> None:
    rng = np.random.default_rng(6)
    p = sp_softmax(rng.normal(size=(2, 3, 1000)), axis=1)  # action axis in the middle
    a = sample_actions(p, np.random.default_rng(7), axis=1)
    b = sample_actions(np.moveaxis(p, 1, -1), np.random.default_rng(7))
    assert a.shape == (2, 1000)
    np.testing.assert_array_equal(a, b)  # same uniforms, same actions, whichever layout
    assert np.all(sample_actions(np.ones((10, 1)), rng) == 0)
    big = sp_softmax(rng.normal(size=(20_000, 40)), axis=1)  # NumPy cumsum path
    drawn = sample_actions(big, rng)
    assert drawn.min() >= 0 and drawn.max() <= 39
    # mean probability of the drawn action equals E_π[π(a)] = Σ π², within 5 standard errors
    picked = big[np.arange(len(big)), drawn]
    expected = (big**2).sum(axis=1)
    assert abs(picked.mean() - expected.mean()) < 5 * picked.std() / np.sqrt(len(big))


def test_check_theta_refuses_bad_shapes_and_values() -> None:
    assert check_theta(np.zeros((2, 3)), (2, 3)).dtype == np.float64
    assert check_theta(np.zeros((5, 2, 3)), (2, 3)).shape == (5, 2, 3)
    with pytest.raises(ValueError, match=r"\(\.\.\., 2, 3\).*\(3, 2\)"):
        check_theta(np.zeros((3, 2)), (2, 3))
    with pytest.raises(ValueError, match="finite"):
        check_theta(np.array([[0.0, np.nan, 0.0], [0.0, 0.0, 0.0]]), (2, 3))

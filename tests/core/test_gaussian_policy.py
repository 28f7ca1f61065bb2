"""The linear-Gaussian policy family (``core.policy``): its log density and score against the
closed form and finite differences, the Box's clipping and uniform draws, and the continuous
actions' liveness, JSON form and action distance."""

from __future__ import annotations

import numpy as np
import pytest

from core.likelihood import _action_term
from core.model import actions_from_json, actions_to_json
from core.policy import BoxActions, gaussian_log_density, gaussian_score, live_steps


def test_the_log_density_is_the_closed_form_of_a_diagonal_gaussian():
    rng = np.random.default_rng(0)
    phi, theta = rng.normal(size=(7, 3)), rng.normal(size=(2, 3))
    sd = np.array([0.3, 1.7])
    a = rng.normal(size=(7, 2)) * 2.0
    mean = phi @ theta.T
    expected = sum(-0.5 * ((a[:, u] - mean[:, u]) / sd[u]) ** 2 - np.log(sd[u])
                   - 0.5 * np.log(2 * np.pi) for u in range(2))
    np.testing.assert_allclose(gaussian_log_density(phi, a, theta, sd), expected, rtol=1e-13)
    # a batch of policies, each on the same rows
    thetas = rng.normal(size=(4, 2, 3))
    batch = gaussian_log_density(phi, a, thetas, sd)
    assert batch.shape == (4, 7)
    np.testing.assert_allclose(batch[2], gaussian_log_density(phi, a, thetas[2], sd), rtol=1e-13)


def test_the_score_is_the_gradient_of_the_log_density():
    rng = np.random.default_rng(1)
    phi, theta = rng.normal(size=(5, 4)), rng.normal(size=(2, 4))
    sd, a = np.array([0.5, 0.8]), rng.normal(size=(5, 2))
    score = gaussian_score(phi, a, theta, sd)  # (5, 2, 4)
    eps = 1e-6
    for u in range(2):
        for f in range(4):
            up, down = theta.copy(), theta.copy()
            up[u, f] += eps
            down[u, f] -= eps
            fd = (gaussian_log_density(phi, a, up, sd) - gaussian_log_density(phi, a, down, sd)) / (2 * eps)
            np.testing.assert_allclose(score[:, u, f], fd, rtol=1e-6, atol=1e-8)


def test_a_box_clips_and_draws_uniformly_within_its_bounds():
    box = BoxActions([-2.0, 0.0], [2.0, 1.0], [0.4, 0.1])
    np.testing.assert_array_equal(box.clip(np.array([[3.0, -1.0], [-0.5, 0.5]])),
                                  [[2.0, 0.0], [-0.5, 0.5]])
    u = box.uniform(200_000, np.random.default_rng(2))
    assert np.all(u >= box.low) and np.all(u <= box.high)
    # mean (low + high) / 2 and variance range² / 12, within 5 standard errors
    se = np.array([4.0, 1.0]) / np.sqrt(12 * 2e5)
    assert np.all(np.abs(u.mean(axis=0) - [0.0, 0.5]) < 5 * se)
    np.testing.assert_allclose(u.var(axis=0), [16 / 12, 1 / 12], rtol=0.01)
    np.testing.assert_array_equal(box.scale, [4.0, 1.0])


@pytest.mark.parametrize("low, high, sd, says", [
    ([-1.0], [np.inf], [0.1], "finite bounds"), ([1.0], [1.0], [0.1], "low < high"),
    ([-1.0], [1.0], [0.0], "sd must be finite and > 0"), ([-1.0, 0.0], [1.0], [0.1], "(U,)")])
def test_a_bad_box_is_refused_by_name(low, high, sd, says):
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
        BoxActions(low, high, sd)


def test_continuous_actions_are_live_until_nan_and_round_trip_through_json():
    a = np.array([[[0.5], [1.25], [np.nan]], [[-2.0], [np.nan], [np.nan]]])  # (2, K=3, U=1)
    np.testing.assert_array_equal(live_steps(a), [[True, True, False], [True, False, False]])
    np.testing.assert_array_equal(live_steps(np.array([[0, 2, -1]])), [[True, True, False]])
    j = actions_to_json(a)
    assert j[0][2] == [None] and j[0][1] == [1.25]
    back = actions_from_json(j, continuous=True)
    np.testing.assert_array_equal(back, a)  # NaN compares equal under assert_array_equal
    assert actions_from_json([[1, -1]], continuous=False).dtype == np.int64


def test_the_action_distance_is_the_applied_actions_over_the_range():
    box = BoxActions([-2.0], [2.0], [0.4])
    a = np.array([[3.0], [1.0], [np.nan]])  # applied: 2, 1, terminal (zero)
    b = np.array([[-1.0], [1.0], [-1.0]])
    # |2 − (−1)| / 4 + 0 + |0 − (−1)/4|
    assert _action_term(a, b, box) == pytest.approx(0.75 + 0.0 + 0.25, abs=1e-15)

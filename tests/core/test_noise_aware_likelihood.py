"""The noise-aware likelihood of the SMC engine (``LearnerConfig.smc_noise_aware``): the
variance of the Monte-Carlo f* from its own rollouts, and what it does to the estimated
log likelihood of a stochastic policy, against exact enumeration on the line walk."""

from __future__ import annotations

import numpy as np
import pytest

from core.expert import AutomatedExpert
from core.likelihood import (
    _query_arrays,
    choice_targets,
    difference_estimates,
    dissimilarity,
    expected_dissimilarity,
    monte_carlo_log_likelihood,
    rollout_dissimilarities,
)
from core.model import LearnerConfig
from core.posterior import prior_posterior, update_posterior
from tests.tiny_domain import (
    LineWalk,
    automated_answers,
    enumerate_paths,
    exact_log_likelihood,
)

DOM = LineWalk()
#: a policy that is far from deterministic: its runs from a start differ, so f* is noisy
STOCHASTIC = np.array([[0.0, 0.0], [0.3, -0.4]])


def _session(n: int, theta: np.ndarray = STOCHASTIC, seed: int = 0):
    cfg = LearnerConfig()
    return automated_answers(DOM, cfg, AutomatedExpert(DOM, cfg, theta=theta), n, seed)


def test_difference_estimates_are_the_plug_in_mean_and_the_rollouts_own_variance():
    qs, _ = _session(4)
    starts, states, actions = _query_arrays(qs)
    thetas = LearnerConfig().sample_prior(DOM, 5, np.random.default_rng(1))
    f_hat, v_hat = difference_estimates(DOM, thetas, starts, states, actions, 6,
                                        np.random.default_rng(2))
    d = expected_dissimilarity(DOM, thetas, starts, states, actions, 6, np.random.default_rng(2))
    np.testing.assert_array_equal(f_hat, d[..., 1] - d[..., 0])  # the same rollouts, bit for bit
    f = rollout_dissimilarities(DOM, thetas, starts, states, actions, 6, np.random.default_rng(2))
    g = f[..., 1] - f[..., 0]
    np.testing.assert_allclose(v_hat, ((g - g.mean(2, keepdims=True)) ** 2).sum(2) / 5 / 6)
    with pytest.raises(ValueError, match="n_rollouts >= 2"):
        difference_estimates(DOM, thetas, starts, states, actions, 1, np.random.default_rng(2))


@pytest.mark.slow
def test_the_variance_estimate_is_unbiased_for_the_exact_variance_of_f_star():
    """By enumeration of the 8 runs of θ from the query's start: Var f̂* = Var g / N, with
    g = f(ξ_B, ξ*) − f(ξ_A, ξ*) over the runs ξ* of θ."""
    q = _session(1)[0][0]
    ps, pa, logp, _ = enumerate_paths(DOM, STOCHASTIC, q.start, DOM.K)
    g = dissimilarity(DOM, ps, pa, q.states[1], q.actions[1]) - dissimilarity(
        DOM, ps, pa, q.states[0], q.actions[0])
    w = np.exp(logp)
    exact_var = float(w @ g**2 - (w @ g) ** 2)
    assert exact_var > 1.0  # a noisy case: the runs of θ differ by more than c = 1
    starts, states, actions = _query_arrays([q])
    v = [difference_estimates(DOM, STOCHASTIC[None], starts, states, actions, 2,
                              np.random.default_rng(s))[1][0, 0] for s in range(4000)]
    # the mean of 4000 draws of a (scaled) one-degree-of-freedom variance: within 6 %
    assert np.mean(v) == pytest.approx(exact_var / 2, rel=0.06)


def test_the_noise_aware_log_likelihood_halves_the_plug_ins_bias_for_a_stochastic_policy():
    """log Φ is concave and steep on the wrong side, so log Φ(f̂*/c) of a noisy f̂* is far
    below the exact log Φ(f*/c) on average (a policy whose runs vary is judged worse than it
    is); Φ(f̂*/sqrt(c² + v̂)) takes the estimate's own noise into account."""
    qs, cs = _session(12)
    _, y = choice_targets(cs)
    exact = exact_log_likelihood(DOM, STOCHASTIC[None], qs, y)[0]

    def mean_estimate(noise_aware: bool) -> float:
        return float(np.mean([monte_carlo_log_likelihood(
            DOM, STOCHASTIC[None], qs, y, 2, 1.0, np.random.default_rng(s),
            noise_aware=noise_aware)[0] for s in range(300)]))

    plug_in, aware = mean_estimate(False) - exact, mean_estimate(True) - exact
    assert plug_in < -30.0  # measured: exact −5.9, plug-in −51 on average
    assert plug_in < aware < 0.0 and abs(aware) < 0.5 * abs(plug_in)  # noise-aware −23
    # a deterministic policy's runs do not vary: both are the exact likelihood
    sure = np.array([[0.0, 0.0], [60.0, 0.0]])  # always right: one run only
    for noise_aware in (False, True):
        got = monte_carlo_log_likelihood(DOM, sure[None], qs, y, 2, 1.0,
                                         np.random.default_rng(0), noise_aware=noise_aware)
        np.testing.assert_allclose(got, exact_log_likelihood(DOM, sure[None], qs, y), atol=1e-6)


def test_the_setting_needs_two_rollouts_and_the_engine_runs_with_it():
    with pytest.raises(ValueError, match="smc_rollouts >= 2"):
        LearnerConfig(smc=True, smc_noise_aware=True, smc_rollouts=1)
    cfg = LearnerConfig(smc=True, n_particles=16, smc_noise_aware=True)
    qs, cs = _session(3)
    post = update_posterior(DOM, cfg, qs, cs, prior_posterior(DOM, cfg, np.random.default_rng(3)),
                            np.random.default_rng(4))
    assert post.samples.shape == (16, *DOM.theta_shape) and np.all(np.isfinite(post.log_post))
    # the particles move by the noise-aware likelihood, so they differ from the plug-in's
    plain = update_posterior(DOM, LearnerConfig(smc=True, n_particles=16), qs, cs,
                             prior_posterior(DOM, cfg, np.random.default_rng(3)),
                             np.random.default_rng(4))
    assert not np.array_equal(post.samples, plain.samples)

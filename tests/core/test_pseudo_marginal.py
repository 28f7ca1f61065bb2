"""The pseudo-marginal SMC engine (``LearnerConfig.smc_pseudo_marginal``): its particles target
the posterior under the expected estimated likelihood exactly, which on the line walk is a sum
over pairs of enumerated runs; the default engine's moves (Monte Carlo within Metropolis) do
not, and drift to policies whose runs vary less."""

from __future__ import annotations

import itertools

import numpy as np
from scipy.special import log_ndtr

from core.expert import AutomatedExpert
from core.likelihood import choice_targets, dissimilarity
from core.model import LearnerConfig, Posterior
from core.posterior import prior_posterior, update_posterior
from tests.tiny_domain import LineWalk, automated_answers, walk_log_prob

DOM = LineWalk()


def _grid_moments(queries, y, pseudo_marginal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd of δ = θ_right − θ_left (all the answers see of θ; a priori N(0, 2σ²) each)
    under the posterior with the exact likelihood Π Φ(±f*/c) or, with ``pseudo_marginal``,
    with the expected 2-rollout estimate Π E Φ(±f̂*/c): f̂* = (g_a + g_b)/2 over two
    independent runs a, b of θ, E the sum over the 8 × 8 pairs of runs of p_a p_b."""
    g = np.linspace(-8.0, 8.0, 161)
    delta = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # (G, 2)
    seqs = np.array(list(itertools.product(range(2), repeat=DOM.K)))  # the 8 runs' actions
    log_w = -(delta**2).sum(1) / (2 * 2 * LearnerConfig().prior_sigma2)
    for q, yj in zip(queries, y, strict=True):
        xs = q.start[0] + np.concatenate([np.zeros((8, 1)), np.cumsum(2 * seqs - 1, 1)], 1)
        gg = (dissimilarity(DOM, xs[..., None], seqs, q.states[1], q.actions[1])
              - dissimilarity(DOM, xs[..., None], seqs, q.states[0], q.actions[0]))  # (8,)
        p = np.exp(walk_log_prob(delta, xs[:, :-1], seqs))  # (G, 8)
        sign = 1.0 if yj == 1.0 else -1.0
        if pseudo_marginal:
            pair = np.exp(log_ndtr(sign * (gg[:, None] + gg[None, :]) / 2))  # (8, 8)
            log_w += np.log(np.einsum("ga,gb,ab->g", p, p, pair))
        else:
            log_w += log_ndtr(sign * (p @ gg))
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    mean = w @ delta
    return mean, np.sqrt(w @ (delta - mean) ** 2)


def _smc_deltas(queries, choices, pseudo_marginal: bool) -> tuple[np.ndarray, Posterior]:
    cfg = LearnerConfig(smc=True, n_particles=256, smc_moves=8,
                        smc_pseudo_marginal=pseudo_marginal)
    post = prior_posterior(DOM, cfg, np.random.default_rng(1))
    for n in range(1, len(queries) + 1):
        post = update_posterior(DOM, cfg, queries[:n], choices[:n], post,
                                np.random.default_rng([2, n]))
    return post.samples[:, 1] - post.samples[:, 0], post


def test_pseudo_marginal_particles_follow_the_expected_likelihood_posterior_exactly():
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 12, 3)
    _, y = choice_targets(cs)
    pm_mean, pm_sd = _grid_moments(qs, y, pseudo_marginal=True)
    d, post = _smc_deltas(qs, cs, pseudo_marginal=True)
    # measured: particles (-0.17, -2.87) ± (0.75, 1.34), the target (-0.08, -2.72) ± (0.78, 1.28)
    assert np.all(np.abs(d.mean(0) - pm_mean) < 0.3 * pm_sd), (d.mean(0), pm_mean, pm_sd)
    assert np.all(np.abs(d.std(0) / pm_sd - 1) < 0.25), (d.std(0), pm_sd)
    # every particle carries its stored estimate, which the next update continues from
    ll = post.state.log_likelihood
    assert ll is not None and ll.shape == (256,) and np.all(ll <= 0.0)
    assert np.array_equal(Posterior.from_dict(post.to_dict()).state.log_likelihood, ll)
    # Monte Carlo within Metropolis (the default) targets neither: it drifts to large |δ|,
    # nearly deterministic policies whose 2-run estimates are not noisy (measured: mean
    # δ_x −5.5 ± 2.5 where both posteriors say −2.5 to −2.7 ± 1.2–1.3)
    mcwm, _ = _smc_deltas(qs, cs, pseudo_marginal=False)
    exact_mean, exact_sd = _grid_moments(qs, y, pseudo_marginal=False)
    assert abs(mcwm.mean(0)[1] - exact_mean[1]) > 1.5 * exact_sd[1]
    assert abs(mcwm.mean(0)[1] - pm_mean[1]) > 1.5 * pm_sd[1]
    assert mcwm.std(0)[1] > 1.5 * pm_sd[1]


def test_the_pseudo_marginal_engine_estimates_the_answers_of_a_posterior_without_estimates():
    """From another engine's or the prior's draws (no stored estimates) it estimates the
    answers they stand for once, and then carries its estimates."""
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 3, 0)
    plain = LearnerConfig(smc=True, n_particles=16)
    post = update_posterior(DOM, plain, qs[:2], cs[:2],
                            prior_posterior(DOM, plain, np.random.default_rng(0)),
                            np.random.default_rng(1))
    assert post.state.log_likelihood is None
    pm = LearnerConfig(smc=True, n_particles=16, smc_pseudo_marginal=True)
    nxt = update_posterior(DOM, pm, qs, cs, post, np.random.default_rng(2))
    ll = nxt.state.log_likelihood
    assert ll is not None and ll.shape == (16,) and np.all(np.isfinite(ll))

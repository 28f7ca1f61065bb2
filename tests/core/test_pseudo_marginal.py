"""The pseudo-marginal SMC engine (``LearnerConfig.smc_pseudo_marginal``): its particles target
the posterior under the expected estimated likelihood exactly, which on the line walk is a sum
over pairs of enumerated runs; the default engine's moves (Monte Carlo within Metropolis) do
not, and drift to policies whose runs vary less."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.special import log_ndtr

from core.domains import builtin_domain
from core.expert import AutomatedExpert
from core.likelihood import choice_targets, dissimilarity
from core.model import LearnerConfig, Posterior
from core.posterior import prior_posterior, update_posterior
from core.pseudo_marginal import answer_log_likelihoods, key_uniforms, keyed_rollouts
from core.rollout import rollout
from tests.tiny_domain import LineWalk, automated_answers, walk_log_prob

DOM = LineWalk()


def _grid_answer_log_likelihoods(queries, y, rollouts: int | None
                                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The grid of δ = θ_right − θ_left (G, 2) (all the answers see of θ; a priori N(0, 2σ²)
    each), its normalised log prior (G,) and every answer's log-likelihood (G, n): the exact
    log Φ(±f*/c) with ``rollouts`` None, else log E Φ(±f̂*/c) under an estimate of f* from
    that many independent runs of θ, the sum over the 8^rollouts tuples of runs (each f̂*
    the mean of their g, each tuple weighted by the product of its runs' probabilities)."""
    g = np.linspace(-8.0, 8.0, 161)
    delta = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # (G, 2)
    seqs = np.array(list(itertools.product(range(2), repeat=DOM.K)))  # the 8 runs' actions
    log_prior = -(delta**2).sum(1) / (2 * 2 * LearnerConfig().prior_sigma2)
    log_prior -= np.log(np.exp(log_prior).sum())
    ll = []
    for q, yj in zip(queries, y, strict=True):
        xs = q.start[0] + np.concatenate([np.zeros((8, 1)), np.cumsum(2 * seqs - 1, 1)], 1)
        gg = (dissimilarity(DOM, xs[..., None], seqs, q.states[1], q.actions[1])
              - dissimilarity(DOM, xs[..., None], seqs, q.states[0], q.actions[0]))  # (8,)
        p = np.exp(walk_log_prob(delta, xs[:, :-1], seqs))  # (G, 8)
        sign = 1.0 if yj == 1.0 else -1.0
        if rollouts is None:
            ll.append(log_ndtr(sign * (p @ gg)))
            continue
        tuples = np.array(list(itertools.product(range(8), repeat=rollouts)))  # (8^R, R)
        weight = np.prod(p[:, tuples], axis=2)  # (G, 8^R)
        ll.append(np.log(weight @ np.exp(log_ndtr(sign * gg[tuples].mean(1)))))
    return delta, log_prior, np.stack(ll, 1)


def _grid_moments(queries, y, pseudo_marginal: bool) -> tuple[np.ndarray, np.ndarray]:
    """Mean and sd of δ under the posterior with the exact likelihood Π Φ(±f*/c) or, with
    ``pseudo_marginal``, with the expected 2-rollout estimate Π E Φ(±f̂*/c)."""
    delta, log_prior, ll = _grid_answer_log_likelihoods(queries, y,
                                                        2 if pseudo_marginal else None)
    log_w = log_prior + ll.sum(1)
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    mean = w @ delta
    return mean, np.sqrt(w @ (delta - mean) ** 2)


def _smc_deltas(queries, choices, pseudo_marginal: bool, min_ess: float = 0.0,
                independent: float = 0.0, evidence_rollouts: int = 0, width: float = 1.5,
                df: float = 0.0) -> tuple[np.ndarray, Posterior]:
    cfg = LearnerConfig(smc=True, n_particles=256, smc_moves=8,
                        smc_pseudo_marginal=pseudo_marginal, smc_min_ess=min_ess,
                        smc_independent=independent, evidence_rollouts=evidence_rollouts,
                        smc_independent_width=width, smc_independent_df=df)
    post = prior_posterior(DOM, cfg, np.random.default_rng(1))
    for n in range(1, len(queries) + 1):
        post = update_posterior(DOM, cfg, queries[:n], choices[:n], post,
                                np.random.default_rng([2, n]))
    return post.samples[:, 1] - post.samples[:, 0], post


@pytest.mark.slow
def test_pseudo_marginal_particles_follow_the_expected_likelihood_posterior_exactly():
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 12, 3)
    _, y = choice_targets(cs)
    pm_mean, pm_sd = _grid_moments(qs, y, pseudo_marginal=True)
    d, post = _smc_deltas(qs, cs, pseudo_marginal=True)
    # measured: particles (-0.17, -2.87) ± (0.75, 1.34), the target (-0.08, -2.72) ± (0.78, 1.28)
    assert np.all(np.abs(d.mean(0) - pm_mean) < 0.3 * pm_sd), (d.mean(0), pm_mean, pm_sd)
    assert np.all(np.abs(d.std(0) / pm_sd - 1) < 0.25), (d.std(0), pm_sd)
    # every particle carries its keys and estimates per answer, which the next update
    # continues from, through a stored posterior too
    keys, ll = post.state.answer_keys, post.state.answer_log_likelihoods
    assert keys is not None and ll is not None
    assert keys.shape == ll.shape == (256, 12) and keys.dtype == np.uint64 and np.all(ll <= 0.0)
    back = Posterior.from_dict(post.to_dict()).state
    assert np.array_equal(back.answer_keys, keys) and np.array_equal(back.answer_log_likelihoods, ll)
    # the stored estimates are those the keys give (replayed, not remembered noise)
    cfg = LearnerConfig(smc=True, smc_pseudo_marginal=True)
    again = answer_log_likelihoods(DOM, post.samples, qs, y, keys, cfg.smc_rollouts,
                                   cfg.learner_sigma_r, cfg.scale(DOM), 0.0,
                                   np.random.default_rng(0))
    np.testing.assert_allclose(again, ll, rtol=1e-12, atol=1e-12)
    # Monte Carlo within Metropolis (the default) targets neither: it drifts to large |δ|,
    # nearly deterministic policies whose 2-run estimates are not noisy (measured: mean
    # δ_x −5.5 ± 2.5 where both posteriors say −2.5 to −2.7 ± 1.2–1.3)
    mcwm, _ = _smc_deltas(qs, cs, pseudo_marginal=False)
    exact_mean, exact_sd = _grid_moments(qs, y, pseudo_marginal=False)
    assert abs(mcwm.mean(0)[1] - exact_mean[1]) > 1.5 * exact_sd[1]
    assert abs(mcwm.mean(0)[1] - pm_mean[1]) > 1.5 * pm_sd[1]
    assert mcwm.std(0)[1] > 1.5 * pm_sd[1]


@pytest.mark.slow
def test_tempered_pseudo_marginal_updates_and_independent_proposals_follow_the_same_posterior():
    """``smc_min_ess``: an update whose weights would collapse goes through tempered targets
    prior · Π_old L̂ · Π_new L̂^β; ``smc_independent``: proposals from the particles' widened
    Gaussian, their density in the acceptance. The particles still end on the same exact
    posterior, and no step's weights fall below the asked effective sample size."""
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 12, 3)
    _, y = choice_targets(cs)
    pm_mean, pm_sd = _grid_moments(qs, y, pseudo_marginal=True)
    d, post = _smc_deltas(qs, cs, pseudo_marginal=True, min_ess=0.6)
    assert np.all(np.abs(d.mean(0) - pm_mean) < 0.3 * pm_sd), (d.mean(0), pm_mean, pm_sd)
    assert np.all(np.abs(d.std(0) / pm_sd - 1) < 0.25), (d.std(0), pm_sd)
    assert post.diagnostics["weight_ess"] >= 0.6 * 256 - 1e-6
    # with every proposal an independent draw from the particles' widened Gaussian (measured:
    # sd 0.98 of the target's; without its density in the acceptance 0.75 and 0.64)
    d, post = _smc_deltas(qs, cs, pseudo_marginal=True, min_ess=0.6, independent=1.0)
    assert np.all(np.abs(d.mean(0) - pm_mean) < 0.3 * pm_sd), (d.mean(0), pm_mean, pm_sd)
    assert np.all(np.abs(d.std(0) / pm_sd - 1) < 0.15), (d.std(0), pm_sd)
    assert 0.0 < post.diagnostics["independent_acceptance"] <= 1.0
    # and from a multivariate t with 2 degrees of freedom (``smc_independent_df``, here with
    # ``smc_independent_width`` 1), its own density in the acceptance (measured: sd 1.00 and
    # 1.02 of the target's, 0.23 of its proposals accepted; with the Gaussian's density in
    # place of the t's 2.6 and 2.4)
    d, post = _smc_deltas(qs, cs, pseudo_marginal=True, min_ess=0.6, independent=1.0,
                          width=1.0, df=2.0)
    assert np.all(np.abs(d.mean(0) - pm_mean) < 0.3 * pm_sd), (d.mean(0), pm_mean, pm_sd)
    assert np.all(np.abs(d.std(0) / pm_sd - 1) < 0.15), (d.std(0), pm_sd)


@pytest.mark.slow
def test_the_pseudo_marginal_evidence_is_that_of_the_model_it_samples():
    """The engine's log evidence, the sum of its updates' log mean weights, estimates that of
    the model its particles sample, log ∫ prior Π_j E L̂_j (a person who judges by 2 runs per
    answer: what the mixture compares with the outcome model's), and not the prequential
    score of the same particles under a sharper likelihood, Σ_n log ∫ π_{n−1} E L̂^(3)_n (3
    runs; ``evidence_rollouts``, which only the default engine reads). Both are sums over
    enumerated runs on the line walk."""
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 12, 3)
    _, y = choice_targets(cs)
    _, log_prior, ll2 = _grid_answer_log_likelihoods(qs, y, 2)
    own = float(np.log(np.exp(log_prior + ll2.sum(1)).sum()))
    _, _, ll3 = _grid_answer_log_likelihoods(qs, y, 3)
    cum = log_prior[:, None] + np.concatenate([np.zeros((len(log_prior), 1)), np.cumsum(ll2, 1)],
                                              1)
    sharper = sum(float(np.log(np.exp(cum[:, n] + ll3[:, n]).sum() / np.exp(cum[:, n]).sum()))
                  for n in range(len(qs)))
    _, post = _smc_deltas(qs, cs, pseudo_marginal=True, evidence_rollouts=16)
    # measured: -5.69 against the exact -5.76 (the sharper score: -5.59)
    assert post.log_evidence == pytest.approx(own, abs=0.15)
    assert abs(post.log_evidence - own) < abs(post.log_evidence - sharper)


def test_the_pseudo_marginal_engine_estimates_the_answers_of_a_posterior_without_estimates():
    """From another engine's or the prior's draws (no stored estimates) it estimates the
    answers they stand for once, and then carries its estimates."""
    qs, cs = automated_answers(DOM, LearnerConfig(), AutomatedExpert(DOM, LearnerConfig()), 3, 0)
    plain = LearnerConfig(smc=True, n_particles=16)
    post = update_posterior(DOM, plain, qs[:2], cs[:2],
                            prior_posterior(DOM, plain, np.random.default_rng(0)),
                            np.random.default_rng(1))
    assert post.state.answer_keys is None
    pm = LearnerConfig(smc=True, n_particles=16, smc_pseudo_marginal=True)
    nxt = update_posterior(DOM, pm, qs, cs, post, np.random.default_rng(2))
    ll = nxt.state.answer_log_likelihoods
    assert ll is not None and ll.shape == (16, 3) and np.all(np.isfinite(ll))


@pytest.mark.parametrize("name", ["cart_pole", "mountain_car", "acrobot"])
def test_keyed_rollouts_run_as_the_rollouts_do_on_the_same_uniforms(name):
    """Given the uniforms :func:`core.rollout.rollout` draws (one per system and step,
    policy-major), the keyed runs are its runs bit for bit, terminal states included."""
    d = builtin_domain(name)
    rng = np.random.default_rng(0)
    th = 2.0 * rng.standard_normal((5, *d.theta_shape))
    starts = d.sample_query_start(3, rng)
    P, Q, N, K = 5, 3, 4, d.K
    r = rollout(d, th, starts, N, K, np.random.default_rng(7))
    g = np.random.default_rng(7)
    u = np.stack([g.random(P * Q * N) for _ in range(K)], -1).reshape(P, Q, N, K)
    states, actions = keyed_rollouts(d, th, starts, u, np.random.default_rng(1))
    np.testing.assert_array_equal(actions, r.actions)
    np.testing.assert_array_equal(states, r.states)
    # keys give uniforms: the same key the same numbers, different keys independent ones
    v = key_uniforms(np.arange(2000, dtype=np.uint64), 40)
    np.testing.assert_array_equal(v, key_uniforms(np.arange(2000, dtype=np.uint64), 40))
    assert np.all((v >= 0) & (v < 1)) and abs(v.mean() - 0.5) < 0.01
    assert abs(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) < 0.05

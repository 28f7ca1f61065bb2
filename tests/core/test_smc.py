"""The long-horizon pieces: the SMC engine, the lapse, the scaled-feature prior, live-only
rollouts, and the learner's own noise scale."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.special import ndtr

from core.domains import builtin_domain
from core.expert import AutomatedExpert
from core.likelihood import dissimilarity, probit_log_likelihood, response_probability
from core.model import LearnerConfig, Posterior
from core.posterior import prior_log_density, prior_posterior, update_posterior
from core.rollout import rollout
from core.smc import rejuvenate, systematic_resample
from tests.tiny_domain import LineWalk, automated_answers, walk_log_prob

DOM = LineWalk()


def _answers(domain, config, n, seed=0, noise="probit"):
    return automated_answers(domain, config, AutomatedExpert(domain, config, noise), n, seed)


def test_systematic_resample_keeps_each_index_floor_or_ceil_of_its_share():
    rng = np.random.default_rng(0)
    for _ in range(20):
        w = rng.dirichlet(np.full(37, 0.3))
        counts = np.bincount(systematic_resample(w, rng), minlength=37)
        assert counts.sum() == 37
        assert np.all(counts >= np.floor(37 * w) - 1e-9) and np.all(counts <= np.ceil(37 * w) + 1e-9)


def test_lapse_bounds_what_an_answer_costs_and_matches_the_closed_form():
    z = np.array([[-7.0, -2.0, 0.0, 1.5, 7.0]])
    y = np.ones(5)
    for lapse in (0.0, 0.05, 0.2):
        ll, dz = probit_log_likelihood(z, y, lapse)
        p = 0.5 * lapse + (1 - lapse) * ndtr(z[0])
        np.testing.assert_allclose(ll, np.log(p).sum(), rtol=1e-10)
        np.testing.assert_allclose(response_probability(0.0, z[0], 1.0, lapse), p, rtol=1e-12)
        # derivative against central differences (each answer alone)
        h = 1e-5
        num = (probit_log_likelihood(z + h, y, lapse)[0] - probit_log_likelihood(z - h, y, lapse)[0])
        assert np.isclose(dz.sum(), num / (2 * h), rtol=1e-5, atol=1e-9)
    # an answer the policy calls impossible costs at most log(λ/2) with a lapse, z²/2 without
    assert probit_log_likelihood(np.array([-40.0]), np.ones(1), 0.05)[0] == pytest.approx(np.log(0.025), rel=1e-9)
    assert probit_log_likelihood(np.array([-40.0]), np.ones(1), 0.0)[0] < -800


def test_scaled_prior_puts_the_bicycle_target_within_a_few_standard_deviations():
    bike = builtin_domain("bicycle")
    scaled = LearnerConfig(feature_scaling=True)
    raw = LearnerConfig(feature_scaling=False)
    s = bike.feature_scale
    assert s[0] == 1.0  # the constant feature does not vary
    # ω over P̂0 is uniform on ±π/150: its standard deviation is (π/150)/√3
    assert s[1] == pytest.approx(np.pi / 150 / np.sqrt(3), rel=0.03)
    target = bike.target_theta[None]
    lp_scaled = prior_log_density(bike, scaled, target)[0][0]
    lp_raw = prior_log_density(bike, raw, target)[0][0]
    assert -10.0 < lp_scaled < -7.5  # the prototype: −8.7
    assert lp_raw < -1e4
    assert np.abs(bike.target_theta * s).max() == pytest.approx(3.66, abs=0.1)
    # the prior's draws have the stated moments
    draws = scaled.sample_prior(bike, 4000, np.random.default_rng(1))
    mean, sd = scaled.prior_moments(bike)
    np.testing.assert_allclose(draws.std(axis=0) / sd, 1.0, atol=0.1)
    np.testing.assert_allclose(mean, 0.0)


def test_without_answers_the_moves_leave_the_prior_invariant_and_reach_it_from_elsewhere():
    """With no data π = N(0, I) in whitened coordinates: draws from it stay distributed so, and
    a population started ten times too narrow spreads out to it."""
    cfg = LearnerConfig(n_particles=400, de_jump=0.1)
    rng = np.random.default_rng(2)
    dim = np.prod(DOM.theta_shape)
    u = rng.standard_normal((400, dim))
    u, _, acc = rejuvenate(DOM, cfg, u, [], np.zeros(0), 2.38 / np.sqrt(dim), 30, rng)
    assert 0.1 < acc < 0.9
    assert abs(u.mean()) < 0.05 and 0.9 < u.var(axis=0).mean() < 1.1
    narrow = 0.1 * rng.standard_normal((400, dim))
    spread, _, _ = rejuvenate(DOM, cfg, narrow, [], np.zeros(0), 0.2, 200, rng)
    assert 0.8 < spread.var(axis=0).mean() < 1.2


def test_smc_concentrates_on_policies_that_explain_the_answers():
    """On the enumerable line walk, after 12 answers the particles explain them far better
    than the prior's draws do (exact likelihood, not the sampler's estimate)."""
    from tests.tiny_domain import exact_log_likelihood

    cfg = LearnerConfig(smc=True, n_particles=64, smc_moves=4, smc_rollouts=8)
    qs, cs = _answers(DOM, cfg, 12)
    y = np.array([{"A": 1.0, "B": 0.0, "equal": 0.5}[c] for c in cs])
    prior = prior_posterior(DOM, cfg, np.random.default_rng(3))
    post = prior
    for n in range(1, 13):  # one answer at a time, as a session runs
        post = update_posterior(DOM, cfg, qs[:n], cs[:n], post, np.random.default_rng([4, n]))
    assert post.samples.shape == (64, *DOM.theta_shape)
    assert post.n_answers == 12 and 1 <= post.diagnostics["ess"] <= 64
    ll_post = exact_log_likelihood(DOM, post.samples, qs, y)
    ll_prior = exact_log_likelihood(DOM, prior.samples, qs, y)
    assert np.median(ll_post) > np.median(ll_prior) + 2.0


def test_smc_is_reproducible_resumes_exactly_and_warm_starts_from_an_older_posterior():
    cfg = LearnerConfig(smc=True, n_particles=16, smc_moves=2, smc_rollouts=2)
    qs, cs = _answers(DOM, cfg, 4)
    prior = prior_posterior(DOM, cfg, np.random.default_rng(5))
    a = update_posterior(DOM, cfg, qs[:2], cs[:2], prior, np.random.default_rng(6))
    b = update_posterior(DOM, cfg, qs[:2], cs[:2], prior, np.random.default_rng(6))
    np.testing.assert_array_equal(a.samples, b.samples)
    back = Posterior.from_dict(a.to_dict())
    c1 = update_posterior(DOM, cfg, qs, cs, a, np.random.default_rng(7))
    c2 = update_posterior(DOM, cfg, qs, cs, back, np.random.default_rng(7))
    np.testing.assert_array_equal(c1.samples, c2.samples)
    np.testing.assert_array_equal(c1.log_post, c2.log_post)
    assert c1.based_on == 2 and c1.n_answers == 4 and c1.provenance == "sampled"
    # skips carry no data: the target stays the prior, and log_post is the log prior
    skipped = update_posterior(DOM, cfg, qs, ["skip"] * 4, prior, np.random.default_rng(8))
    np.testing.assert_allclose(skipped.log_post, prior_log_density(DOM, cfg, skipped.samples)[0])


def test_live_only_rollouts_step_only_live_systems_with_the_same_distribution():
    bike = builtin_domain("bicycle")
    cfg = LearnerConfig(feature_scaling=True)
    thetas = cfg.sample_prior(bike, 8, np.random.default_rng(9))  # they fall within ~100 steps
    starts = bike.sample_query_start(4, np.random.default_rng(10))
    full = rollout(bike, thetas, starts, 64, 300, np.random.default_rng(11))
    live = rollout(bike, thetas, starts, 64, 300, np.random.default_rng(12), live_only=True)
    fall_full = (full.actions >= 0).sum(-1)  # steps taken before the fall, (P, Q, N)
    fall_live = (live.actions >= 0).sum(-1)
    assert fall_full.mean() < 250  # most systems did fall, so live-only stepping was used
    se = np.sqrt((fall_full.var() + fall_live.var()) / fall_full.size)
    assert abs(fall_full.mean() - fall_live.mean()) < 4 * se
    # per policy, the mean fall time agrees too
    per_full, per_live = fall_full.mean(axis=(1, 2)), fall_live.mean(axis=(1, 2))
    assert np.corrcoef(per_full, per_live)[0, 1] > 0.9
    # a fallen bicycle stays where it fell, and its later actions are -1
    k = fall_live.reshape(-1)
    states = live.states.reshape(-1, 301, 5)
    acts = live.actions.reshape(-1, 300)
    for i in np.flatnonzero(k < 290)[:20]:
        assert np.all(acts[i, k[i]:] == -1) and np.all(acts[i, : k[i]] >= 0)
        np.testing.assert_array_equal(states[i, k[i] + 1 :], np.broadcast_to(states[i, k[i]], (300 - k[i], 5)))
    # while every system is live the two paths are one: the target never falls from P̂0
    a = rollout(bike, bike.target_theta, starts, 4, 300, np.random.default_rng(13))
    b = rollout(bike, bike.target_theta, starts, 4, 300, np.random.default_rng(13), live_only=True)
    np.testing.assert_array_equal(a.states, b.states)
    with pytest.raises(ValueError, match="no score"):
        rollout(bike, bike.target_theta, starts, 1, 3, np.random.default_rng(0), live_only=True,
                with_score=True)


def test_the_learner_noise_scale_tempers_the_learner_but_not_the_automated_expert():
    cfg = LearnerConfig(noise_scale=5.0)
    assert cfg.learner_sigma_r == 5.0
    qs, _ = _answers(DOM, LearnerConfig(), 3)
    a = AutomatedExpert(DOM, cfg)
    b = AutomatedExpert(DOM, LearnerConfig())
    for i, q in enumerate(qs):  # the expert's answers do not depend on the learner's scale
        assert a.answer(q, np.random.default_rng(i)) == b.answer(q, np.random.default_rng(i))


def test_defaults_one_engine_where_rollouts_are_cheap_and_the_long_horizon_model_on_bicycle():
    bike = LearnerConfig.for_domain(builtin_domain("bicycle"))
    assert bike.smc and bike.mode_search and bike.select_from_search
    assert bike.feature_scaling and bike.noise_scale > 1 and bike.lapse > 0
    for name in ("mountain_car", "cart_pole", "acrobot"):
        c = LearnerConfig.for_domain(builtin_domain(name))
        assert c.smc and not c.mode_search  # the engine measured better; the search did not help
        assert not c.feature_scaling and c.noise_scale == 1 and c.lapse == 0  # the paper's model
        assert not LearnerConfig.for_domain(builtin_domain(name), smc=False).smc
    for name in ("cart_pole_pymunk", "acrobot_pymunk"):  # rollouts ~70x dearer: HMC
        assert not LearnerConfig.for_domain(builtin_domain(name)).smc
    # the paper's configuration is one set of overrides away
    paper = LearnerConfig.for_domain(builtin_domain("bicycle"), smc=False, feature_scaling=False,
                                     noise_scale=1.0, lapse=0.0)
    assert not paper.smc and paper.learner_sigma_r == 1.0


def test_the_mode_search_climbs_the_exact_log_posterior_and_is_what_is_reported():
    from core.posterior import reweight_posterior
    from core.selectors import make_selector
    from tests.tiny_domain import exact_log_likelihood

    cfg = LearnerConfig(smc=True, n_particles=32, smc_moves=2, smc_rollouts=8, mode_search=True,
                        mode_candidates=32, mode_elites=8, mode_iterations=3,
                        select_from_search=True)
    qs, cs = _answers(DOM, cfg, 10, seed=1)
    y = np.array([{"A": 1.0, "B": 0.0, "equal": 0.5}[c] for c in cs])

    def exact(thetas):
        return prior_log_density(DOM, cfg, thetas)[0] + exact_log_likelihood(DOM, thetas, qs, y)

    post = prior_posterior(DOM, cfg, np.random.default_rng(2))
    assert post.search is None
    for n in range(1, 11):
        post = update_posterior(DOM, cfg, qs[:n], cs[:n], post, np.random.default_rng([3, n]))
    assert post.search.shape == (8, *DOM.theta_shape)
    # the reported policy is the elites' mean, and it is near the mode: better than the median
    # posterior draw by the exact log posterior
    np.testing.assert_array_equal(post.map_theta, post.search.mean(axis=0))
    assert exact(post.map_theta[None])[0] > np.median(exact(post.samples))
    # restored from its dict, a provisional reweighting, and the selectors all keep the search
    back = Posterior.from_dict(post.to_dict())
    np.testing.assert_array_equal(back.search, post.search)
    rew = reweight_posterior(post, np.zeros(32), 1, np.random.default_rng(4))
    np.testing.assert_array_equal(rew.search, post.search)
    q = make_selector("ebc", DOM, cfg).select(post, np.random.default_rng(5))
    assert all(any(np.array_equal(t, e) for e in post.search) for t in q.thetas)


def test_without_feature_scaling_the_prior_is_the_papers_to_the_last_bit():
    """The HMC engine's first mass matrix is exactly σ² (√2² is not 2 in floating point, and
    one ulp there changes every later chain and the documented results)."""
    cfg = LearnerConfig()
    post = prior_posterior(DOM, cfg, np.random.default_rng(0))
    assert np.all(post.state.inv_mass == cfg.prior_sigma2)
    again = cfg.prior_mu + np.sqrt(cfg.prior_sigma2) * np.random.default_rng(0).standard_normal(
        (cfg.n_draws, *DOM.theta_shape))
    np.testing.assert_array_equal(post.samples, again)


def _exact_log_c_posterior(queries, y, config, log_c):
    """The exact marginal posterior of log c on the grid ``log_c (G,)`` -> ``(G,)`` weights.

    On the line walk two actions make π depend on θ only through δ = θ_right − θ_left, with
    prior N(0, 2σ² I); d(ξ, δ) is an exact sum over the 2^K action sequences, so the joint
    posterior of (δ, log c) is summed on a grid."""
    g = np.linspace(-5.0, 5.0, 41)
    delta = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # (P, 2)
    z = _exact_f(queries, delta)
    lp = (-0.25 * (delta**2).sum(1) / config.prior_sigma2)[:, None] \
        - 0.5 * ((log_c - np.log(config.learner_sigma_r)) / config.noise_log_sd) ** 2
    ll = np.stack([probit_log_likelihood(z / np.exp(c), y)[0] for c in log_c], axis=1)
    joint = np.exp(lp + ll - (lp + ll).max())
    marginal = joint.sum(0)
    return marginal / marginal.sum()


def _exact_f(queries, delta):
    """f* = d(ξ_B, δ) − d(ξ_A, δ) of every query for every ``delta (P, 2)`` -> ``(P, D)``."""
    from tests.tiny_domain import enumerate_paths

    z = np.empty((len(delta), len(queries)))
    for i, q in enumerate(queries):
        states, seqs, _, _ = enumerate_paths(DOM, np.zeros(DOM.theta_shape), q.start, DOM.K)
        logp = walk_log_prob(delta, states[:, :DOM.K, 0], seqs)  # log P(sequence | δ)
        f = [dissimilarity(DOM, states, seqs, q.states[j], q.actions[j]) for j in (0, 1)]
        w = np.exp(logp)
        z[:, i] = w @ f[1] - w @ f[0]
    return z


@pytest.mark.slow
def test_the_inferred_response_noise_follows_the_exact_posterior_of_a_careful_and_a_careless_expert():
    """``noise_log_sd`` > 0: every particle carries its own c. Against the exact posterior of
    log c (enumeration on the line walk), the particles' mean log c is close for an expert
    answering with σ_r = 0.3 and one with σ_r = 3, and the careless one is inferred the noisier.
    (With few rollouts the Monte-Carlo noise of d adds to c: the particles overstate it.)"""
    from core.likelihood import choice_targets
    from tests.tiny_domain import exact_log_likelihood

    cfg = LearnerConfig(smc=True, n_particles=96, smc_moves=4, smc_rollouts=128,
                        noise_log_sd=1.0)
    log_c = np.linspace(-4.0, 3.0, 71)
    means = {}
    for sigma in (0.3, 3.0):
        qs, cs = _answers(DOM, LearnerConfig(), 14, seed=0, noise=f"probit:{sigma}")
        _, y = choice_targets(cs)
        theta = np.array([[[0.3, -0.2], [1.0, 0.5]]])  # the δ shortcut is the full model's f
        np.testing.assert_allclose(
            probit_log_likelihood(_exact_f(qs, theta[:, 1] - theta[:, 0]) / 0.7, y)[0],
            exact_log_likelihood(DOM, theta, qs, y, sigma_r=0.7))
        exact = _exact_log_c_posterior(qs, y, cfg, log_c)
        post = prior_posterior(DOM, cfg, np.random.default_rng(1))
        assert post.noise.shape == (96,)
        for n in range(1, len(qs) + 1):
            post = update_posterior(DOM, cfg, qs[:n], cs[:n], post, np.random.default_rng([2, n]))
        inferred = np.log(post.noise).mean()
        means[sigma] = (float(exact @ log_c), inferred)
        assert abs(inferred - exact @ log_c) < 0.35, means
        assert post.diagnostics["noise_q10"] <= post.diagnostics["noise_median"] <= post.diagnostics["noise_q90"]
    assert means[3.0][0] > means[0.3][0] + 0.8 and means[3.0][1] > means[0.3][1] + 0.8, means


def test_an_inferred_noise_travels_with_its_draws_through_resume_provisional_queries_and_selectors():
    """Each draw's c is stored with it (to_dict), resampled with it (a provisional query's
    reweighting) and read by the selectors; a session with it replays bit for bit. HMC cannot
    infer it."""
    import dataclasses

    from core.protocol import provisional_query
    from core.selectors import SELECTOR_NAMES, make_selector

    cfg = LearnerConfig(smc=True, n_particles=16, smc_moves=2, smc_rollouts=2, noise_log_sd=0.5,
                        n_candidates=40, bald_candidates=40)
    qs, cs = _answers(DOM, cfg, 4)
    assert (qs, cs) != ([], []) and [q.states.tobytes() for q in qs] == \
        [q.states.tobytes() for q in _answers(DOM, cfg, 4)[0]]
    post = update_posterior(DOM, cfg, qs[:3], cs[:3],
                            prior_posterior(DOM, cfg, np.random.default_rng(3)),
                            np.random.default_rng(4))
    back = Posterior.from_dict(post.to_dict())
    np.testing.assert_array_equal(back.noise, post.noise)
    assert post.typical_noise(cfg) == np.median(post.noise) and post.noise.std() > 0
    rew, _, _ = provisional_query(DOM, cfg, "ebc", 0, post, qs[3:], cs[3:])
    pairs = {(t.tobytes(), c) for t, c in zip(post.samples, post.noise, strict=True)}
    assert all((t.tobytes(), c) in pairs for t, c in zip(rew.samples, rew.noise, strict=True))
    for name in SELECTOR_NAMES:
        sel = make_selector(name, DOM, cfg)
        q1 = sel.select(post, np.random.default_rng(5))
        np.testing.assert_array_equal(q1.states, sel.select(back, np.random.default_rng(5)).states)
    # EBC and BALD read each draw's c: with every c tiny the answers are certain, with every c
    # huge they are coin flips and every candidate scores 0 (the first is taken)
    for name in ("ebc", "bald"):
        sel = make_selector(name, DOM, cfg)
        sure = sel.select(dataclasses.replace(post, noise=post.noise * 1e-3), np.random.default_rng(5))
        blind = sel.select(dataclasses.replace(post, noise=post.noise * 1e6), np.random.default_rng(5))
        assert sure.states.tobytes() != blind.states.tobytes()
    with pytest.raises(ValueError, match="needs the SMC engine"):
        LearnerConfig(smc=False, noise_log_sd=0.5)
    fixed = LearnerConfig(smc=True, n_particles=16, smc_moves=2, smc_rollouts=2)
    assert prior_posterior(DOM, fixed, np.random.default_rng(3)).noise is None


def test_the_surprise_response_model_samples_its_exact_posterior():
    """``surprise_response``: the likelihood Φ(±(L_A − L_B)/c) is exact, so the SMC targets the
    posterior itself. On the line walk it depends on θ only through δ = θ_right − θ_left, whose
    posterior is summed on a grid with L in closed form (log σ(±δ·φ) step by step); the
    particles' mean and spread of δ agree with it, and differ from the distance model's."""
    from core.likelihood import choice_targets

    qs, cs = _answers(DOM, LearnerConfig(), 12, seed=3)
    _, y = choice_targets(cs)
    cfg = LearnerConfig(smc=True, n_particles=128, smc_moves=6, surprise_response=True,
                        noise_scale=0.7)
    g = np.linspace(-6.0, 6.0, 121)
    delta = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)  # (G, 2)
    L = walk_log_prob(delta, np.stack([q.states[:, :-1, 0] for q in qs]),
                      np.stack([q.actions for q in qs]))  # (G, D, 2)
    log_w = -0.25 * (delta**2).sum(1) / cfg.prior_sigma2 + probit_log_likelihood(
        (L[..., 0] - L[..., 1]) / cfg.learner_sigma_r, y)[0]
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    exact_mean = w @ delta
    exact_sd = np.sqrt(w @ (delta - exact_mean) ** 2)
    post = prior_posterior(DOM, cfg, np.random.default_rng(1))
    for n in range(1, len(qs) + 1):
        post = update_posterior(DOM, cfg, qs[:n], cs[:n], post, np.random.default_rng([2, n]))
    d = post.samples[:, 1] - post.samples[:, 0]
    assert np.all(np.abs(d.mean(0) - exact_mean) < 0.3 * exact_sd), (d.mean(0), exact_mean, exact_sd)
    assert np.all(np.abs(d.std(0) / exact_sd - 1) < 0.35), (d.std(0), exact_sd)
    paper = prior_posterior(DOM, LearnerConfig(smc=True, n_particles=128, smc_moves=6),
                            np.random.default_rng(1))
    for n in range(1, len(qs) + 1):
        paper = update_posterior(DOM, LearnerConfig(smc=True, n_particles=128, smc_moves=6),
                                 qs[:n], cs[:n], paper, np.random.default_rng([2, n]))
    pd = paper.samples[:, 1] - paper.samples[:, 0]
    assert np.any(np.abs(pd.mean(0) - exact_mean) > 0.5 * exact_sd), (pd.mean(0), exact_mean)

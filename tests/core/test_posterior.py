import numpy as np
import pytest

from core.domains import builtin_domain
from core.learner import (
    AutomatedExpert,
    LearnerConfig,
    Posterior,
    answer_log_likelihood,
    prior_posterior,
    reweight_posterior,
    select_query,
    update_posterior,
)
from core.protocol import provisional_query
from core.seeding import session_rng
from tests.tiny_domain import LineWalk, exact_log_likelihood

DOM = LineWalk()


def _data(n, seed=0):
    cfg = LearnerConfig()
    rng = np.random.default_rng(seed)
    post = prior_posterior(DOM, cfg, rng)
    qs = [select_query(DOM, cfg, "random", post, rng) for _ in range(n)]
    expert = AutomatedExpert(DOM, cfg, noise="noiseless")
    return qs, [expert.answer(q, rng) for q in qs]


@pytest.mark.slow
def test_probit_posterior_matches_exact_reference():
    """Posterior draws after 6 answers against importance sampling of the prior with the exact
    (enumerated) likelihood: 4000 prior draws, self-normalised."""
    qs, cs = _data(6)
    cfg = LearnerConfig(n_chains=16, n_samples=40, n_warmup=20, n_references=8,
                        n_rollouts_per_reference=60)
    runs = []
    for seed in (1, 2, 3, 4):  # independent sessions, pooled: short chains are correlated
        rng = np.random.default_rng(seed)
        post = prior_posterior(DOM, cfg, rng)
        for n in range(1, len(qs) + 1):  # one answer at a time, warm-started
            post = update_posterior(DOM, cfg, qs[:n], cs[:n], post, rng)
        runs.append(post.samples.reshape(len(post.samples), -1))
    draws = np.concatenate(runs)

    ref_rng = np.random.default_rng(2)
    prior = np.sqrt(2.0) * ref_rng.standard_normal((4000, 2, 2))
    y = np.array([1.0 if c == "A" else 0.0 for c in cs])
    logw = exact_log_likelihood(DOM, prior, qs, y)
    w = np.exp(logw - logw.max())
    w /= w.sum()
    flat = prior.reshape(4000, -1)
    ref_mean = w @ flat
    ref_sd = np.sqrt(w @ (flat - ref_mean) ** 2)
    assert 1.0 / (w**2).sum() > 300  # the reference itself is well resolved
    assert np.all(np.abs(draws.mean(0) - ref_mean) < 0.3 * ref_sd + 0.05)
    np.testing.assert_allclose(draws.std(0), ref_sd, rtol=0.3)
    assert post.diagnostics["acceptance"] > 0.5
    assert post.n_answers == 6


def test_posterior_round_trips_through_dict():
    qs, cs = _data(3)
    cfg = LearnerConfig(n_chains=4, n_samples=5, n_warmup=3)
    rng = np.random.default_rng(3)
    post = update_posterior(DOM, cfg, qs, cs, prior_posterior(DOM, cfg, rng), rng)
    back = Posterior.from_dict(post.to_dict())
    np.testing.assert_array_equal(back.samples, post.samples)
    np.testing.assert_array_equal(back.map_theta, post.map_theta)
    assert back.state.step_size == post.state.step_size and back.diagnostics == post.diagnostics
    # the restored sampler continues exactly as the original
    a = update_posterior(DOM, cfg, qs, cs, post, np.random.default_rng(9))
    b = update_posterior(DOM, cfg, qs, cs, back, np.random.default_rng(9))
    np.testing.assert_array_equal(a.samples, b.samples)


def test_map_is_highest_log_posterior_draw():
    qs, cs = _data(4)
    cfg = LearnerConfig(n_chains=4, n_samples=6, n_warmup=3)
    rng = np.random.default_rng(4)
    post = update_posterior(DOM, cfg, qs, cs, prior_posterior(DOM, cfg, rng), rng)
    assert post.samples.shape == (24, 2, 2)
    np.testing.assert_array_equal(post.map_theta, post.samples[np.argmax(post.log_post)])


@pytest.mark.slow
def test_map_scores_are_an_independent_estimate_of_the_exact_log_posterior():
    """With ``independent_map`` the draws are scored on fresh rollouts: against the enumerated
    likelihood they agree within Monte-Carlo error, and they are not the sampler's energies."""
    qs, cs = _data(5)
    y = np.array([1.0 if c == "A" else 0.0 for c in cs])
    kw = dict(n_chains=4, n_samples=5, n_warmup=3, n_rollouts_per_reference=2000)
    post = update_posterior(DOM, LearnerConfig(**kw), qs, cs,
                            prior_posterior(DOM, LearnerConfig(**kw), np.random.default_rng(1)),
                            np.random.default_rng(2))
    flat = post.samples.reshape(len(post.samples), -1)
    exact = -0.5 * (flat**2).sum(1) / 2.0 + exact_log_likelihood(DOM, post.samples, qs, y)
    # compared as probabilities per draw: the log of a small probability magnifies MC error.
    # An importance-sampling error is heavy-tailed over draws (one far from the references has
    # few effective rollouts), so the typical draw is held tight and the worst one looser. The
    # worst of the 20 was within 0.02 on the machine this test was written on and 0.031 off on
    # one whose float rounding differs (mean 0.0025 there; 8000 rollouts: 0.007, but 4x the time)
    err = np.abs(np.exp(post.log_post) - np.exp(exact))
    assert err.mean() < 0.01 and err.max() < 0.05, err
    sampler = update_posterior(DOM, LearnerConfig(**kw, independent_map=False), qs, cs,
                               prior_posterior(DOM, LearnerConfig(**kw), np.random.default_rng(1)),
                               np.random.default_rng(2))
    np.testing.assert_array_equal(sampler.samples, post.samples)  # same chains either way
    assert not np.array_equal(sampler.log_post, post.log_post)
    np.testing.assert_allclose(np.exp(sampler.log_post), np.exp(exact), atol=0.02)


def test_skips_carry_no_data():
    qs, cs = _data(3)
    cfg = LearnerConfig(n_chains=4, n_samples=5, n_warmup=3)
    prev = prior_posterior(DOM, cfg, np.random.default_rng(5))
    skipped = update_posterior(DOM, cfg, qs, ["skip"] * 3, prev, np.random.default_rng(6))
    # with no data the target is the prior: log posterior = log prior exactly
    flat = skipped.samples.reshape(len(skipped.samples), -1)
    np.testing.assert_allclose(skipped.log_post, -0.5 * (flat**2).sum(1) / 2.0)


def test_mountain_car_learns_towards_the_target():
    """A short EBC run on Mountain Car: the MAP policy pushes with the velocity, as θ* does."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig.for_domain(dom)
    post = prior_posterior(dom, cfg, session_rng(0, 0, "posterior"))
    expert = AutomatedExpert(dom, cfg)
    qs, cs = [], []
    for n in range(15):
        qs.append(select_query(dom, cfg, "ebc", post, session_rng(0, n, "select")))
        cs.append(expert.answer(qs[-1], session_rng(0, n, "expert")))
        post = update_posterior(dom, cfg, qs, cs, post, session_rng(0, n + 1, "posterior"))
    theta = post.map_theta
    # weight difference on the normalised velocity feature: push right when v > 0
    assert theta[1, 1] - theta[0, 1] > 1.0


def test_update_refuses_misaligned_answers():
    qs, cs = _data(2)
    cfg = LearnerConfig(n_chains=4, n_samples=2)
    with pytest.raises(ValueError, match="2 queries but 1 choices"):
        update_posterior(DOM, cfg, qs, cs[:1], prior_posterior(DOM, cfg, np.random.default_rng()),
                         np.random.default_rng())


def test_answer_log_likelihood_matches_exact_enumeration():
    qs, cs = _data(3)
    cfg = LearnerConfig(reweight_rollouts=80_000)
    thetas = np.sqrt(2.0) * np.random.default_rng(7).standard_normal((5, 2, 2))
    for q, c in zip(qs, cs, strict=True):
        y = np.array([1.0 if c == "A" else 0.0])
        exact = exact_log_likelihood(DOM, thetas, [q], y)
        est = answer_log_likelihood(DOM, cfg, thetas, q, c, np.random.default_rng(8))
        # compared as probabilities (far in the tail log Φ(z) ≈ −z²/2 magnifies any error):
        # sd(f) ≈ 5 gives z an MC sd of about 2·5/√80000 ≈ 0.035, so P an sd below 0.015
        np.testing.assert_allclose(np.exp(est), np.exp(exact), atol=0.05)
    assert np.array_equal(answer_log_likelihood(DOM, cfg, thetas, qs[0], "skip",
                                                np.random.default_rng()), np.zeros(5))


def test_reweighting_resamples_each_draw_in_proportion_to_its_weight():
    """Systematic resampling keeps draw i floor(M w_i) or ceil(M w_i) times, and the weights'
    ESS is 1/Σw²; no data leaves every draw once."""
    cfg = LearnerConfig(n_chains=10, n_samples=30)
    base = prior_posterior(DOM, cfg, np.random.default_rng(1))
    M = len(base.samples)
    log_lik = np.random.default_rng(2).normal(0.0, 1.5, M)
    out = reweight_posterior(base, log_lik, 2, np.random.default_rng(3))
    w = np.exp(log_lik - log_lik.max())
    w /= w.sum()
    flat = base.samples.reshape(M, -1)
    counts = np.array([np.all(out.samples.reshape(M, -1) == row, axis=1).sum() for row in flat])
    assert counts.sum() == M
    assert np.all((counts == np.floor(M * w)) | (counts == np.ceil(M * w)))
    assert out.diagnostics["weight_ess"] == pytest.approx(1.0 / np.sum(w * w))
    assert out.n_answers == 2 and out.provenance == "reweighted" and out.based_on == 0
    same = reweight_posterior(base, np.zeros(M), 1, np.random.default_rng(4))
    np.testing.assert_array_equal(same.samples, base.samples)
    assert same.diagnostics["weight_ess"] == pytest.approx(M)


def test_provisional_query_reuses_known_likelihoods_exactly():
    qs, cs = _data(4)
    cfg = LearnerConfig(n_chains=4, n_samples=5, n_candidates=4)
    base = prior_posterior(DOM, cfg, np.random.default_rng(5))
    post, query, log_liks = provisional_query(DOM, cfg, "qbd", 3, base, qs, cs)
    assert len(log_liks) == 4 and post.n_answers == 4
    again, query2, log_liks2 = provisional_query(DOM, cfg, "qbd", 3, base, qs, cs, log_liks[:3])
    np.testing.assert_array_equal(again.samples, post.samples)
    np.testing.assert_array_equal(query2.states, query.states)
    np.testing.assert_array_equal(log_liks2[3], log_liks[3])
    with pytest.raises(ValueError, match="answers after its base"):
        provisional_query(DOM, cfg, "qbd", 3, base, [], [])


def test_array_sizes_follow_the_shapes_the_learner_builds():
    """The sizes the API bounds are those of the arrays really built (Mountain Car, 3 answers)."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(n_chains=3, n_samples=4, n_references=2, n_rollouts_per_reference=5)
    sizes = cfg.array_sizes(dom, 3)
    post = prior_posterior(dom, cfg, np.random.default_rng(0))
    assert sizes["the posterior draws"] == post.samples.size
    qs = [select_query(dom, cfg, "random", post, np.random.default_rng(i)) for i in range(3)]
    from core.likelihood import ISLikelihood
    lik = ISLikelihood(dom, qs, np.ones(3), post.samples[:2], 5, 1.0, np.random.default_rng(1))
    # live steps: at most K per rollout (fewer once a run reaches the goal)
    assert lik.n_steps * dom.n_actions * cfg.n_chains <= sizes["the sampler's kernel"]
    assert sizes["the likelihood's rollouts"] == 3 * 2 * 5 * (dom.K + 1) * dom.state_dim

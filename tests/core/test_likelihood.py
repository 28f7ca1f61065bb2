import numpy as np
import pytest
from scipy.stats import norm

from core.domains import builtin_domain
from core.learner import LearnerConfig, Query
from core.likelihood import (
    ISLikelihood,
    choice_targets,
    dissimilarity,
    dissimilarity_gradient,
    expected_dissimilarity,
    probit_log_likelihood,
    response_probability,
)
from core.policy import log_probs
from core.rollout import rollout
from tests.tiny_domain import LineWalk, enumerate_paths, exact_d_and_grad, walk_log_prob

DOM = LineWalk()
THETA = np.array([[0.3, -0.4], [-0.2, 0.6]])
START = np.array([0.25])


def _fixed_trajectory(actions):
    states = np.empty((len(actions) + 1, 1))
    states[0] = START
    for k, a in enumerate(actions):
        states[k + 1] = DOM.step(states[k : k + 1], np.array([a]), None)
    return states, np.array(actions, dtype=np.int64)


def test_dissimilarity_closed_form():
    s_a, a_a = _fixed_trajectory([1, 1, 0])
    s_b, a_b = _fixed_trajectory([0, 1, 0])
    # states differ by 2 from t=1 on (3 states), actions differ at t=0 by |(-1) - 1| = 2
    assert dissimilarity(DOM, s_a, a_a, s_b, a_b) == pytest.approx(2 * 3 + 2)
    assert dissimilarity(DOM, s_a, a_a, s_b, a_b, scale=np.array([2.0])) == pytest.approx(3 + 2)
    # terminal steps (-1) count as the zero action
    assert dissimilarity(DOM, s_a, np.array([1, -1, -1]), s_a, np.array([1, 1, 0])) == pytest.approx(2)


def test_d_and_gradient_match_exact_enumeration():
    states, actions = _fixed_trajectory([1, 0, 1])
    d_exact, g_exact = exact_d_and_grad(DOM, THETA, START, states, actions)
    rng = np.random.default_rng(0)
    n = 200_000
    d_mc = expected_dissimilarity(DOM, THETA[None], START[None], states[None, None],
                                  actions[None, None], n, rng)[0, 0, 0]
    ps, pa, logp, _ = enumerate_paths(DOM, THETA, START, 3)
    f = dissimilarity(DOM, ps, pa, states, actions)
    sd = np.sqrt((np.exp(logp) * (f - d_exact) ** 2).sum())
    assert abs(d_mc - d_exact) < 4 * sd / np.sqrt(n)
    d_est, g_est = dissimilarity_gradient(DOM, THETA, START, states, actions, n, rng)
    assert abs(d_est - d_exact) < 4 * sd / np.sqrt(n)
    # gradient within 4 standard errors, estimated from independent repeats
    reps = np.stack([dissimilarity_gradient(DOM, THETA, START, states, actions, 2000, rng)[1]
                     for _ in range(50)])
    se = reps.std(axis=0) / np.sqrt(50)
    assert np.all(np.abs(reps.mean(axis=0) - g_exact) < 4 * se + 1e-9)
    assert np.all(np.abs(g_est - g_exact) < 0.05 * np.abs(g_exact).max())


def test_baseline_is_unbiased_and_lowers_variance():
    states, actions = _fixed_trajectory([1, 1, 1])
    _, g_exact = exact_d_and_grad(DOM, THETA, START, states, actions)
    rng = np.random.default_rng(1)
    with_b = np.stack([dissimilarity_gradient(DOM, THETA, START, states, actions, 20, rng)[1]
                       for _ in range(2000)])
    without = np.stack([dissimilarity_gradient(DOM, THETA, START, states, actions, 20, rng,
                                               baseline=False)[1] for _ in range(2000)])
    for est in (with_b, without):
        se = est.std(axis=0) / np.sqrt(len(est))
        assert np.all(np.abs(est.mean(axis=0) - g_exact) < 4.5 * se)
    assert with_b.var(axis=0).sum() < 0.5 * without.var(axis=0).sum()


def test_probit_likelihood_and_derivative():
    z = np.array([[-40.0, -1.0, 0.0, 2.0, 40.0]])
    y = np.array([1.0, 0.0, 0.5, 1.0, 0.0])
    ll, dz = probit_log_likelihood(z, y)
    ref = (y * norm.logcdf(z) + (1 - y) * norm.logcdf(-z)).sum()
    assert np.isfinite(ll).all() and ll[0] == pytest.approx(ref, rel=1e-10)
    h = 1e-6
    for i in range(5):
        zp, zm = z.copy(), z.copy()
        zp[0, i] += h
        zm[0, i] -= h
        fd = (probit_log_likelihood(zp, y)[0] - probit_log_likelihood(zm, y)[0]) / (2 * h)
        assert dz[0, i] == pytest.approx(fd[0], rel=1e-4, abs=1e-6)
    assert response_probability(0.0, 1.0, 1.0) == pytest.approx(norm.cdf(1.0))


def test_choice_targets():
    keep, y = choice_targets(["A", "skip", "B", "equal"])
    assert keep.tolist() == [0, 2, 3] and y.tolist() == [1.0, 0.0, 0.5]
    with pytest.raises(ValueError, match="'maybe'"):
        choice_targets(["maybe"])


def _queries(n, rng):
    starts = DOM.sample_start(n, rng)
    thetas = rng.normal(0, 1, (2, 2, 2))
    r = rollout(DOM, thetas, starts, 1, 3, rng)
    return [Query(starts[i], r.states[:, i, 0], r.actions[:, i, 0], thetas) for i in range(n)]


def test_is_surrogate_gradient_matches_finite_differences():
    rng = np.random.default_rng(3)
    qs = _queries(6, rng)
    y = np.array([1.0, 0.0, 1.0, 0.5, 0.0, 1.0])
    refs = rng.normal(0, 0.5, (4, 2, 2))
    lik = ISLikelihood(DOM, qs, y, refs, 8, 1.0, rng)
    theta = rng.normal(0, 0.5, (3, 2, 2))
    _, grad = lik(theta)
    h = 1e-3  # the per-step log probabilities are float32: a smaller h drowns in rounding
    for idx in np.ndindex(2, 2):
        tp, tm = theta.copy(), theta.copy()
        tp[:, idx[0], idx[1]] += h
        tm[:, idx[0], idx[1]] -= h
        fd = (lik(tp)[0] - lik(tm)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, idx[0], idx[1]], fd, rtol=1e-2, atol=1e-3)


def test_is_surrogate_converges_to_exact_likelihood():
    """With many rollouts, the surrogate's log likelihood at θ approaches the exact one."""
    rng = np.random.default_rng(4)
    qs = _queries(3, rng)
    y = np.array([1.0, 0.0, 1.0])
    refs = np.stack([THETA, THETA + 0.3, THETA - 0.3])
    lik = ISLikelihood(DOM, qs, y, refs, 20_000, 1.0, rng)
    exact = []
    for q in qs:
        d_a, _ = exact_d_and_grad(DOM, THETA, q.start, q.states[0], q.actions[0])
        d_b, _ = exact_d_and_grad(DOM, THETA, q.start, q.states[1], q.actions[1])
        exact.append(d_b - d_a)
    d = lik.expected_dissimilarities(THETA[None])[0]  # (D, 2)
    # 60,000 rollouts per query: Monte-Carlo error of f* is about 0.02
    np.testing.assert_allclose(d[:, 1] - d[:, 0], exact, atol=0.1)
    ll_exact = probit_log_likelihood(np.array(exact)[None], y)[0][0]
    assert lik(THETA[None])[0][0] == pytest.approx(ll_exact, abs=0.2)
    ess = lik.importance_ess(THETA[None])
    assert np.all(ess > 0.5 * lik.N)


@pytest.mark.parametrize("gain", [1.0, 30.0])  # 30: logits large enough to need the shift
def test_is_surrogate_matches_direct_weights_with_terminal_states(gain):
    """On Cart-Pole (three actions, poles that fall within a query, so padded steps), the
    surrogate's d equals self-normalised importance sampling computed step by step from the
    same rollouts with core.policy.log_probs, and its gradient matches finite differences."""
    dom = builtin_domain("cart_pole")
    rng = np.random.default_rng(7)
    starts = dom.sample_query_start(5, rng)
    pair = rng.normal(0, 1.5, (2,) + dom.theta_shape)
    made = rollout(dom, pair, starts, 1, dom.K, rng)
    qs = [Query(starts[i], made.states[:, i, 0], made.actions[:, i, 0], pair) for i in range(5)]
    y = np.array([1.0, 0.0, 1.0, 0.5, 0.0])
    refs = rng.normal(0, 1.5, (3,) + dom.theta_shape)
    thetas = gain * rng.normal(0, 1.0, (2,) + dom.theta_shape)
    lik = ISLikelihood(dom, qs, y, refs, 6, 1.0, np.random.default_rng(11))
    r = rollout(dom, refs, starts, 6, dom.K, np.random.default_rng(11))  # the same rollouts
    assert (r.actions < 0).any(), "no pole fell: the padded steps go untested"
    K, live = dom.K, r.actions >= 0
    phi = dom.features(r.states[..., :K, :].reshape(-1, dom.state_dim)).reshape(live.shape + (-1,))
    safe = np.where(live, r.actions, 0)

    def path_logp(theta):  # (R, Q, n)
        lp = np.take_along_axis(log_probs(phi, theta), safe[..., None], -1)[..., 0]
        return np.where(live, lp, 0.0).sum(axis=-1)

    log_q = np.log(np.mean([np.exp(path_logp(t)) for t in refs], axis=0))
    f = dissimilarity(dom, r.states[..., None, :, :], r.actions[..., None, :],
                      np.stack([q.states for q in qs])[None, :, None],
                      np.stack([q.actions for q in qs])[None, :, None])  # (R, Q, n, 2)
    got = lik.expected_dissimilarities(thetas)
    # the per-rollout path log probabilities themselves, rollouts ordered (query, reference, n)
    want_logp = np.stack([np.swapaxes(path_logp(t), 0, 1).reshape(-1) for t in thetas])
    np.testing.assert_allclose(lik._log_path_probs(thetas, with_pi=False)[0], want_logp,
                               rtol=1e-5, atol=1e-4 * gain)
    for c, theta in enumerate(thetas):
        logw = path_logp(theta) - log_q
        w = np.exp(logw - logw.max(axis=(0, 2), keepdims=True))
        w /= w.sum(axis=(0, 2), keepdims=True)
        want = (w[..., None] * f).sum(axis=(0, 2))  # (Q, 2)
        np.testing.assert_allclose(got[c], want, rtol=1e-4, atol=1e-4 * gain)
    _, grad = lik(thetas)
    h = 1e-3 * gain
    for idx in [(0, 0), (1, 2), (2, 3)]:
        tp, tm = thetas.copy(), thetas.copy()
        tp[:, idx[0], idx[1]] += h
        tm[:, idx[0], idx[1]] -= h
        fd = (lik(tp)[0] - lik(tm)[0]) / (2 * h)
        np.testing.assert_allclose(grad[:, idx[0], idx[1]], fd, rtol=2e-2, atol=1e-2)


def test_is_surrogate_with_no_data_is_flat():
    lik = ISLikelihood(DOM, [], np.zeros(0), np.zeros((2, 2, 2)), 4, 1.0, np.random.default_rng())
    ll, g = lik(np.ones((5, 2, 2)))
    assert ll.shape == (5,) and np.all(ll == 0) and np.all(g == 0)


def test_learner_config_refuses_bad_values():
    with pytest.raises(ValueError, match="n_chains"):
        LearnerConfig(n_chains=0)
    with pytest.raises(ValueError, match="unknown learner settings: bogus"):
        LearnerConfig.from_dict({"bogus": 1})


def _line_walk_log_prob(theta, states, actions):
    """Σ_t log π(a_t|s_t) of one run on the line walk, in closed form."""
    return float(walk_log_prob((theta[1] - theta[0])[None], states[:-1, 0], actions)[0])


def test_action_surprise_is_minus_the_runs_log_probability():
    """The surprise model's d: −log P(ξ's actions | ξ's states, θ), in closed form on the line
    walk for every policy and every run of every query."""
    from core.likelihood import action_surprise

    runs = [_fixed_trajectory(a) for a in ([1, 0, 1], [0, 0, 0], [1, 1, 0])]
    states = np.stack([s for s, _ in runs]).reshape(3, 1, 4, 1)  # 3 queries of one run each
    actions = np.stack([a for _, a in runs]).reshape(3, 1, 3)
    thetas = np.stack([THETA, -2 * THETA, np.zeros((2, 2))])
    got = action_surprise(DOM, thetas, states, actions)
    assert got.shape == (3, 3, 1)
    for p, theta in enumerate(thetas):
        for q, (s, a) in enumerate(runs):
            assert got[p, q, 0] == pytest.approx(-_line_walk_log_prob(theta, s, a), rel=1e-12)
    assert got[2] == pytest.approx(3 * np.log(2))  # θ = 0: three fair coin flips


def test_action_surprise_counts_the_steps_after_a_terminal_state_as_uniform():
    """On Cart-Pole (three actions), runs whose pole falls: each step before the fall counts
    −log π of the action taken, one state at a time, and each step after it log 3."""
    from core.likelihood import action_surprise

    dom = builtin_domain("cart_pole")
    rng = np.random.default_rng(3)
    starts = dom.sample_query_start(6, rng)
    pair = rng.normal(0, 3.0, (2,) + dom.theta_shape)
    made = rollout(dom, pair, starts, 1, dom.K, rng)
    states = np.swapaxes(made.states[:, :, 0], 0, 1)  # (Q, 2, K+1, S)
    actions = np.swapaxes(made.actions[:, :, 0], 0, 1)
    assert (actions < 0).any(), "no pole fell: the terminal steps go untested"
    thetas = rng.normal(0, 1.0, (4,) + dom.theta_shape)
    got = action_surprise(dom, thetas, states, actions)
    for p in range(4):
        for q in range(6):
            for j in range(2):
                want = 0.0
                for k in range(dom.K):
                    a = actions[q, j, k]
                    if a >= 0:
                        phi = dom.features(states[q, j, k][None])
                        want -= log_probs(phi, thetas[p])[0, a]
                    else:
                        want += np.log(3.0)
                assert got[p, q, j] == pytest.approx(want, rel=1e-10, abs=1e-12)


def test_the_surprise_likelihood_is_exact_and_draws_no_random_numbers():
    """``surprise=True``: log P(D|θ) = Σ log Φ(±(L_A − L_B)/c), the same for any generator and
    without drawing from it."""
    from core.likelihood import monte_carlo_log_likelihood

    s_a, a_a = _fixed_trajectory([1, 1, 0])
    s_b, a_b = _fixed_trajectory([0, 1, 0])
    q = Query(START, np.stack([s_a, s_b]), np.stack([a_a, a_b]), np.stack([THETA, THETA]))
    thetas = np.stack([THETA, -THETA])
    rng = np.random.default_rng(5)
    before = rng.bit_generator.state
    for y in (1.0, 0.0, 0.5):
        got = monte_carlo_log_likelihood(DOM, thetas, [q], np.array([y]), 8, 0.7, rng,
                                         surprise=True)
        for p, theta in enumerate(thetas):
            z = (_line_walk_log_prob(theta, s_a, a_a) - _line_walk_log_prob(theta, s_b, a_b)) / 0.7
            want = y * norm.logcdf(z) + (1 - y) * norm.logcdf(-z)
            assert got[p] == pytest.approx(want, rel=1e-12)
    assert rng.bit_generator.state == before
    # a provisional query's reweighting reads the same model
    from core.posterior import answer_log_likelihood

    cfg = LearnerConfig(smc=True, surprise_response=True, noise_scale=0.7)
    got = answer_log_likelihood(DOM, cfg, thetas, q, "B", rng)
    want = monte_carlo_log_likelihood(DOM, thetas, [q], np.array([0.0]), 8, 0.7, rng,
                                      surprise=True)
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert rng.bit_generator.state == before
    with pytest.raises(ValueError, match="surprise_response.*needs the SMC engine"):
        LearnerConfig(smc=False, surprise_response=True)

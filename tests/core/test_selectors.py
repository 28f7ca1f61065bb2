import dataclasses

import numpy as np
import pytest
from scipy.stats import norm

from core.domains import builtin_domain
from core.learner import AutomatedExpert, LearnerConfig, Query, prior_posterior, select_query
from core.likelihood import dissimilarity
from core.policy import probs
from core.selectors import (
    _disagreement_proposal,
    _uniform_proposal,
    action_information,
    bald_scores,
    ebc_scores,
    make_selector,
    model_information,
    qbd_choice,
    qbd_threshold,
)


def _brute_force_ebc(p_theta):
    """The paper's expected variational distance, term by term, with the normalising constant
    P(y|q,D) estimated from the same posterior draws."""
    S, M = p_theta.shape
    out = np.zeros(M)
    for m in range(M):
        for y in (1, 0):
            lik = [p_theta[s, m] if y == 1 else 1 - p_theta[s, m] for s in range(S)]
            pred = sum(lik) / S
            change = sum(abs(1 - lik[s] / pred) for s in range(S)) / S
            out[m] += pred * change
    return out


def test_ebc_score_matches_brute_force():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, (7, 5))
    p[:, 0] = 0.5  # all agree: no expected change
    np.testing.assert_allclose(ebc_scores(p), _brute_force_ebc(p), rtol=1e-12)
    assert ebc_scores(p)[0] == 0.0
    # maximal disagreement: half certain of A, half of B
    assert ebc_scores(np.array([[1.0], [1.0], [0.0], [0.0]]))[0] == pytest.approx(1.0)


def _brute_force_mutual_information(p_theta):
    """I(y; θ) = Σ_s Σ_y P(s) P(y|s) log(P(y|s) / P(y)) over the equally weighted draws s, by
    enumeration of the joint distribution of (draw, answer)."""
    S, M = p_theta.shape
    out = np.zeros(M)
    for m in range(M):
        pred = {1: sum(p_theta[:, m]) / S, 0: sum(1 - p_theta[:, m]) / S}
        for s in range(S):
            for y in (1, 0):
                lik = p_theta[s, m] if y == 1 else 1 - p_theta[s, m]
                if lik > 0:
                    out[m] += lik / S * np.log(lik / pred[y])
    return out


def test_bald_score_is_the_mutual_information_by_enumeration():
    rng = np.random.default_rng(0)
    p = rng.uniform(0, 1, (9, 6))
    p[:, 0] = 0.3  # all draws agree: the answer says nothing about θ
    p[:, 1] = [0.0, 1.0] * 4 + [1.0]  # certain draws, split 4 : 5
    np.testing.assert_allclose(bald_scores(p), _brute_force_mutual_information(p),
                               rtol=1e-12, atol=1e-15)
    assert bald_scores(p)[0] == pytest.approx(0.0, abs=1e-15)
    # draws certain and split evenly: one bit (log 2 nats), the most a binary answer carries
    assert bald_scores(np.array([[1.0], [0.0]]))[0] == pytest.approx(np.log(2.0))
    # BALD and EBC differ: disagreeing but unsure draws carry less information than sure ones
    unsure, sure = np.array([[0.3], [0.7]]), np.array([[0.0], [0.4]])
    assert ebc_scores(unsure)[0] == pytest.approx(ebc_scores(sure)[0])
    assert bald_scores(sure)[0] > bald_scores(unsure)[0]


def test_model_information_is_the_mutual_information_of_answer_and_model_by_enumeration():
    rng = np.random.default_rng(1)
    p_target, p_outcome = rng.uniform(0, 1, (5, 4)), rng.uniform(0, 1, (7, 4))
    q = 0.3
    brute = np.zeros(4)
    for m in range(4):
        joint = {(k, y): pk * (a if y else 1 - a) for k, pk, a in
                 ((0, 1 - q, p_target[:, m].mean()), (1, q, p_outcome[:, m].mean()))
                 for y in (0, 1)}
        py = {y: joint[0, y] + joint[1, y] for y in (0, 1)}
        brute[m] = sum(v * np.log(v / ((1 - q if k == 0 else q) * py[y]))
                       for (k, y), v in joint.items())
    np.testing.assert_allclose(model_information(p_target, p_outcome, q), brute, rtol=1e-12)
    # the models predict the same answer: it says nothing about the person's model
    same = np.full((3, 2), 0.8)
    assert model_information(same, same, 0.5) == pytest.approx([0.0, 0.0], abs=1e-15)
    # each model sure of its own answer: the answer tells the model, H(0.3) nats
    h = -(0.3 * np.log(0.3) + 0.7 * np.log(0.7))
    assert model_information(np.ones((2, 1)), np.zeros((2, 1)), 0.3)[0] == pytest.approx(h)


def _opposed_posterior(dom, cfg):
    """Posterior draws: three of a near-deterministic θ* and three of its opposite."""
    post = prior_posterior(dom, cfg, np.random.default_rng(3))
    strong = 10.0 * dom.target_theta
    samples = np.stack([strong] * 3 + [-strong] * 3)
    return dataclasses.replace(post, samples=samples, log_post=np.zeros(6))


def test_bald_finds_the_disagreeing_pair_among_its_candidates():
    """As QBD below: draws of θ* and of its opposite; the answer is informative only about a
    pair of opposite policies, and BALD scores its bald_candidates in one batch."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(n_chains=2, n_samples=3, bald_candidates=12, ebc_samples=6,
                        ebc_rollouts=2)
    post = _opposed_posterior(dom, cfg)
    for seed in range(5):
        q = make_selector("bald", dom, cfg).select(post, np.random.default_rng(seed))
        assert not np.array_equal(q.thetas[0], q.thetas[1])


def test_action_information_is_the_mutual_information_by_enumeration():
    rng = np.random.default_rng(4)
    p = rng.dirichlet(np.ones(3), size=(5, 7))  # (P draws, n states, A actions)
    p[:, 0] = [0.2, 0.3, 0.5]  # every draw acts alike: nothing to learn there
    expected = np.zeros(7)
    for n in range(7):
        mean = p[:, n].mean(axis=0)
        for s in range(5):
            for a in range(3):
                expected[n] += p[s, n, a] / 5 * np.log(p[s, n, a] / mean[a])
    np.testing.assert_allclose(action_information(p), expected, rtol=1e-12, atol=1e-15)
    assert action_information(p)[0] == pytest.approx(0.0, abs=1e-15)


def test_the_default_bald_proposal_is_the_uniform_one():
    """bald_screen = 1 and no split pairs: BALD's candidates are the uniform ones, draw for draw."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig()
    pool = cfg.sample_prior(dom, 9, np.random.default_rng(0))
    a = _uniform_proposal(dom, cfg, pool, np.random.default_rng(5), 30)
    b = _disagreement_proposal(dom, cfg, pool, np.random.default_rng(5), 30)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_bald_screen_keeps_the_starts_where_the_draws_disagree():
    """A uniform policy and a mild θ*: they disagree most where θ* is surest. Of 8 · 50
    screened starts the 50 kept lie above the 80 % quantile of the disagreement over P̂0."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(bald_screen=8)
    pool = np.stack([np.zeros(dom.theta_shape), 0.3 * dom.target_theta])
    starts, _ = _disagreement_proposal(dom, cfg, pool, np.random.default_rng(6), 50)
    kept = action_information(probs(dom.features(starts), pool))
    fresh = dom.sample_query_start(20000, np.random.default_rng(7))
    over_p0 = action_information(probs(dom.features(fresh), pool))
    assert kept.min() >= np.quantile(over_p0, 0.8)
    assert kept.mean() > 2 * over_p0.mean()


@pytest.mark.parametrize("split", [False, True])
def test_bald_split_pairs_pair_draws_that_act_differently(split):
    """Draws of a firm θ* and of its opposite, two of each: split pairs always join the two
    kinds, uniform pairs about half the time."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(bald_split_pairs=split)
    strong = 10.0 * dom.target_theta
    pool = np.stack([strong, strong, -strong, -strong])
    _, idx = _disagreement_proposal(dom, cfg, pool, np.random.default_rng(8), 400)
    mixed = np.mean((idx[:, 0] < 2) != (idx[:, 1] < 2))
    if split:
        assert mixed > 0.97
    else:
        assert 0.4 < mixed < 0.6


def test_qbd_threshold():
    assert norm.cdf(qbd_threshold(1.0)) == pytest.approx(0.95)
    assert qbd_threshold(2.0) == pytest.approx(2 * qbd_threshold(1.0))


@pytest.mark.parametrize("name", ["random", "qbd", "ebc", "bald"])
def test_selectors_pose_valid_queries(name):
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(n_chains=4, n_samples=5, n_candidates=6, ebc_samples=8,
                        bald_candidates=10)
    post = prior_posterior(dom, cfg, np.random.default_rng(1))
    q = select_query(dom, cfg, name, post, np.random.default_rng(2))
    assert q.start.shape == (2,) and q.states.shape == (2, dom.K + 1, 2)
    assert q.actions.shape == (2, dom.K) and q.thetas.shape == (2, 2, 8)
    np.testing.assert_array_equal(q.states[:, 0], np.stack([q.start, q.start]))
    flat = post.samples.reshape(len(post.samples), -1)
    from_posterior = [any(np.array_equal(t.ravel(), s) for s in flat) for t in q.thetas]
    # Random draws its policies from the prior afresh; QBD and EBC from the posterior draws
    assert all(from_posterior) == (name != "random")
    again = select_query(dom, cfg, name, post, np.random.default_rng(2))
    np.testing.assert_array_equal(again.states, q.states)
    assert Query.from_dict(q.to_dict()).to_dict() == q.to_dict()


def test_qbd_choice_takes_first_passing_else_largest():
    assert qbd_choice(np.array([0.5, 2.0, 3.0]), 1.0) == 1
    assert qbd_choice(np.array([0.5, 0.9, 0.2]), 1.0) == 1


def test_qbd_finds_the_disagreeing_pair():
    """Posterior draws: near-deterministic θ* and its opposite. Pairs of the same policy barely
    differ from the same start; QBD must pose a pair of opposite policies."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(n_chains=2, n_samples=3, n_candidates=20)
    post = _opposed_posterior(dom, cfg)
    for seed in range(5):
        q = make_selector("qbd", dom, cfg).select(post, np.random.default_rng(seed))
        assert not np.array_equal(q.thetas[0], q.thetas[1])
        g = dissimilarity(dom, q.states[0], q.actions[0], q.states[1], q.actions[1])
        assert g > qbd_threshold(cfg.sigma_r)


def test_unknown_selector_refused():
    dom = builtin_domain("mountain_car")
    with pytest.raises(ValueError, match="unknown selector 'best'"):
        make_selector("best", dom, LearnerConfig())


def test_expert_answers_follow_the_response_model():
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(expert_rollouts=200)
    rng = np.random.default_rng(5)
    post = prior_posterior(dom, cfg, rng)
    q = select_query(dom, cfg, "random", post, rng)
    probit = AutomatedExpert(dom, cfg, noise="probit")
    d_a, d_b = probit.distances(q, np.random.default_rng(6))
    p = norm.cdf((d_b - d_a) / cfg.sigma_r)
    answers = [probit.answer(q, np.random.default_rng(i)) for i in range(400)]
    freq = np.mean([a == "A" for a in answers])
    assert abs(freq - p) < 4 * np.sqrt(p * (1 - p) / 400) + 0.05
    noiseless = AutomatedExpert(dom, cfg, noise="noiseless")
    assert noiseless.answer(q, np.random.default_rng(7)) == ("A" if d_b > d_a else "B")


def test_expert_prefers_the_target_run():
    """A run of θ* itself against a run of the opposite policy: the noiseless expert picks θ*."""
    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig()
    from core.rollout import rollout

    rng = np.random.default_rng(8)
    start = np.array([[-0.5, 0.02]])
    thetas = np.stack([-dom.target_theta, dom.target_theta])
    r = rollout(dom, thetas, start, 1, dom.K, rng)
    q = Query(start[0], r.states[:, 0, 0], r.actions[:, 0, 0], thetas)
    assert AutomatedExpert(dom, cfg, noise="noiseless").answer(q, rng) == "B"
    equal = Query(start[0], r.states[[1, 1], 0, 0], r.actions[[1, 1], 0, 0], thetas[[1, 1]])
    assert AutomatedExpert(dom, cfg, noise="equal").answer(equal, rng) == "equal"


def test_the_reward_judge_prefers_the_run_that_earns_more_over_the_query():
    """The `reward` preset ignores θ*: on Cart-Pole it prefers the run that keeps the pole
    nearer upright and centred (each step costs the squared angle and position, a fallen step
    the most), whichever policy drove it."""
    from core.rollout import rollout, trajectory_returns

    dom = builtin_domain("cart_pole")
    judge = AutomatedExpert(dom, LearnerConfig(), noise="reward")
    rng = np.random.default_rng(9)
    starts = dom.sample_query_start(20, rng)
    thetas = np.stack([dom.target_theta, np.zeros(dom.theta_shape)])
    r = rollout(dom, thetas, starts, 1, dom.K, rng)
    seen = set()
    for i in range(20):
        q = Query(starts[i], r.states[:, i, 0], r.actions[:, i, 0], thetas)
        r_a, r_b = trajectory_returns(dom, q.states, q.actions)
        want = "A" if r_a > r_b else "B" if r_b > r_a else "equal"
        assert judge.answer(q, np.random.default_rng(i)) == want
        seen.add(want)
        swapped = Query(starts[i], q.states[::-1], q.actions[::-1], thetas[::-1])
        assert judge.answer(swapped, rng) == {"A": "B", "B": "A", "equal": "equal"}[want]
    assert "A" in seen  # the target's run earned more at least once
    same = Query(starts[0], r.states[[0, 0], 0, 0], r.actions[[0, 0], 0, 0], thetas[[0, 0]])
    assert judge.answer(same, rng) == "equal"


def test_unknown_expert_noise_refused():
    with pytest.raises(ValueError, match="unknown expert noise 'loud'"):
        AutomatedExpert(builtin_domain("mountain_car"), LearnerConfig(), noise="loud")


@pytest.mark.slow
def test_a_preset_with_its_parameter_answers_as_that_expert():
    """``probit:σ`` answers with σ whatever σ_r the learner's config holds (the same uniform
    decides as for an expert configured with σ), and ``mistake:ε`` flips a share ε of the
    noiseless answers (binomial bounds over 2000 draws)."""
    from core.expert import parse_noise

    dom = builtin_domain("mountain_car")
    cfg = LearnerConfig(expert_rollouts=64)
    rng = np.random.default_rng(11)
    post = prior_posterior(dom, cfg, rng)
    qs = [select_query(dom, cfg, "random", post, rng) for _ in range(6)]
    wide = AutomatedExpert(dom, cfg, noise="probit:3")
    configured = AutomatedExpert(dom, LearnerConfig(expert_rollouts=64, sigma_r=3.0))
    assert wide.sigma_r == 3.0 and AutomatedExpert(dom, cfg).sigma_r == cfg.sigma_r
    for i, q in enumerate(qs):
        assert wide.answer(q, np.random.default_rng(i)) == configured.answer(q, np.random.default_rng(i))
    q = qs[0]
    truth = AutomatedExpert(dom, cfg, noise="noiseless").answer(q, np.random.default_rng(0))
    for rate in (0.0, 0.2):
        expert = AutomatedExpert(dom, cfg, noise=f"mistake:{rate}")
        flips = np.mean([expert.answer(q, np.random.default_rng(i)) != truth for i in range(2000)])
        assert abs(flips - rate) < 4 * np.sqrt(0.2 * 0.8 / 2000)
    assert parse_noise("equal:0.5") == ("equal", 0.5) and parse_noise("skip") == ("skip", None)
    for bad, message in [("mistake:0.6", r"must be in \[0, 0.5\], got 0.6"),
                         ("probit:0", r"must be in \(0, 1000\], got 0"),
                         ("probit:nan", "must be in"), ("reward:1", "takes no parameter"),
                         ("equal:wide", "'wide' is not a number")]:
        with pytest.raises(ValueError, match=message):
            AutomatedExpert(dom, cfg, noise=bad)


@pytest.mark.parametrize("name", ["ebc", "bald"])
def test_the_surprise_model_scores_the_candidates_by_their_actions_log_probabilities(name):
    """With ``surprise_response`` EBC and BALD score the same candidates (the same generator)
    by P(y|q,θ) = Φ((L_A − L_B)/c) instead of the distance model's: valid queries, repeatable,
    and the distance model does not make their choice on every seed."""
    dom = builtin_domain("cart_pole")
    base = LearnerConfig(smc=True, n_particles=12, n_candidates=10, ebc_samples=8,
                         bald_candidates=10)
    surprise = dataclasses.replace(base, surprise_response=True)
    post = prior_posterior(dom, base, np.random.default_rng(1))
    differs = 0
    for seed in range(6):
        q = select_query(dom, surprise, name, post, np.random.default_rng(seed))
        assert q.states.shape == (2, dom.K + 1, dom.state_dim)
        again = select_query(dom, surprise, name, post, np.random.default_rng(seed))
        np.testing.assert_array_equal(again.actions, q.actions)
        paper = select_query(dom, base, name, post, np.random.default_rng(seed))
        differs += not np.array_equal(paper.states, q.states)
    assert differs > 0


def test_qbd_keeps_its_threshold_in_units_of_f_under_the_surprise_model():
    """Under the surprise model the learner's c is in nats; QBD's disagreement is a distance,
    so its threshold takes the expert's σ_r: a c a hundred times larger changes nothing there,
    where under the distance model it raises the bar past every candidate."""
    dom = builtin_domain("mountain_car")
    post = prior_posterior(dom, LearnerConfig(smc=True, n_particles=12),
                           np.random.default_rng(4))

    def pick(**kw):
        cfg = LearnerConfig(smc=True, n_particles=12, n_candidates=20, **kw)
        return make_selector("qbd", dom, cfg).select(post, np.random.default_rng(9)).states

    np.testing.assert_array_equal(pick(surprise_response=True, noise_scale=100.0),
                                  pick(surprise_response=True))
    assert not np.array_equal(pick(noise_scale=100.0), pick())

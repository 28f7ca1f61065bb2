"""The posterior predictive probability of an answer (core.predictive): against the exact
enumerated likelihood of the tiny domain, the closed form of two identical runs, the
provisional query's own reweighted draws, and a table of running scores."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.domains import builtin_domain
from core.learner import LearnerConfig, answer_log_likelihood, prior_posterior, select_query
from core.model import Query
from core.outcome import reweight_rewards
from core.predictive import (
    PROBABILITY_FLOOR,
    answer_probability,
    probability_of_a,
    running_scores,
    selected_from,
)
from core.protocol import provisional_query
from core.rollout import rollout
from core.seeding import session_rng
from tests.tiny_domain import LineWalk, exact_log_likelihood

DOM = LineWalk()


def _posterior_and_query(cfg: LearnerConfig, seed: int = 0):
    rng = np.random.default_rng(seed)
    post = prior_posterior(DOM, cfg, rng)
    return post, select_query(DOM, cfg, "random", post, rng)


def test_the_predictive_is_the_mean_of_the_exact_likelihood_over_the_draws() -> None:
    """With many rollouts the Monte Carlo P(A | q, θ_i) is the enumerated one: their mean over
    the posterior's draws is P(A | q, D) within the rollouts' error."""
    cfg = LearnerConfig(reweight_rollouts=4000)
    post, q = _posterior_and_query(cfg, seed=3)
    exact = float(np.mean(np.exp(exact_log_likelihood(DOM, post.samples, [q], [1.0],
                                                      cfg.learner_sigma_r))))
    p_a = probability_of_a(DOM, cfg, post, q, seed=5, index=0)
    assert 0.0 < p_a < 1.0
    assert abs(p_a - exact) < 0.02, (p_a, exact)


def test_a_pair_of_one_run_twice_is_a_coin_and_p_a_p_b_sum_to_one() -> None:
    cfg = LearnerConfig()
    post, q = _posterior_and_query(cfg)
    same = replace(q, states=np.stack([q.states[0]] * 2), actions=np.stack([q.actions[0]] * 2))
    assert probability_of_a(DOM, cfg, post, same, seed=1, index=0) == pytest.approx(0.5, abs=1e-12)
    rng = lambda: session_rng(1, 0, "reweight")  # noqa: E731 - the stream the predictive uses
    per_a = np.exp(answer_log_likelihood(DOM, cfg, post.samples, q, "A", rng()))
    per_b = np.exp(answer_log_likelihood(DOM, cfg, post.samples, q, "B", rng()))
    np.testing.assert_allclose(per_a + per_b, 1.0, rtol=1e-12)
    assert probability_of_a(DOM, cfg, post, q, seed=1, index=0) == pytest.approx(per_a.mean())


def test_a_provisional_query_is_predicted_from_the_draws_it_was_selected_from() -> None:
    """selected_from rebuilds the reweighted posterior provisional_query selected from, draw for
    draw; with no answers since the base it is the base itself."""
    cfg = LearnerConfig()
    base, q0 = _posterior_and_query(cfg)
    rng = np.random.default_rng(9)
    q1 = select_query(DOM, cfg, "random", base, rng)
    assert selected_from(DOM, cfg, 4, base, [], []) is base
    reweighted, _, _ = provisional_query(DOM, cfg, "random", 4, base, [q0, q1], ["A", "B"])
    again = selected_from(DOM, cfg, 4, base, [q0, q1], ["A", "B"])
    np.testing.assert_array_equal(again.samples, reweighted.samples)
    assert again.n_answers == 2


def test_a_posterior_sure_of_the_target_predicts_the_targets_side() -> None:
    """Every draw a near-deterministic policy θ (10 θ*): its own run against a uniform-random
    run is answered on its side with probability above ½, on the other side below."""
    cfg = LearnerConfig(reweight_rollouts=64)
    post, _ = _posterior_and_query(cfg)
    theta = 10.0 * DOM.target_theta
    sure = replace(post, samples=np.stack([theta] * len(post.samples)))
    rng = np.random.default_rng(2)
    start = DOM.sample_query_start(1, rng)
    thetas = np.stack([theta, np.zeros(DOM.theta_shape)])
    r = rollout(DOM, thetas, start, 1, DOM.K, rng)
    q = Query(start[0], r.states[:, 0, 0], r.actions[:, 0, 0], thetas)
    if np.array_equal(q.actions[0], q.actions[1]):
        pytest.skip("the random run happened to act as the target")
    assert probability_of_a(DOM, cfg, sure, q, seed=0, index=0) > 0.5
    swapped = Query(q.start, q.states[::-1], q.actions[::-1], q.thetas[::-1])
    assert probability_of_a(DOM, cfg, sure, swapped, seed=0, index=0) < 0.5


def test_running_scores_table() -> None:
    p_a = [0.8, 0.3, 0.5, 0.9, 0.5, 0.0]
    choices = ["A", "A", "equal", "B", "A", "B"]
    got = running_scores(p_a, choices)
    logs = np.log([0.8, 0.3, 0.1, 0.5, 1.0])
    expect_acc = [1.0, 0.5, 0.5, 1 / 3, 1.5 / 4, 2.5 / 5]
    expect_log = [logs[0], logs[:2].mean(), logs[:2].mean(), logs[:3].mean(), logs[:4].mean(),
                  logs.mean()]
    np.testing.assert_allclose([g[0] for g in got], expect_acc)
    np.testing.assert_allclose([g[1] for g in got], expect_log)
    assert np.isnan(running_scores([0.4], ["skip"])[0][0])
    assert running_scores([1.0], ["B"])[0][1] == pytest.approx(np.log(PROBABILITY_FLOOR))
    assert [answer_probability(0.7, c) for c in ("A", "B", "equal", "skip")] == \
        [0.7, pytest.approx(0.3), None, None]


def test_with_both_models_the_predictive_mixes_them_by_the_outcome_probability() -> None:
    """The outcome model's P(A) is its particles' mean likelihood (reweight_rewards' evidence),
    P(A) + P(B) = 1 under it too, and the predictive is the two models' mixture by p."""
    d = builtin_domain("mountain_car")
    cfg = LearnerConfig.for_domain(d, outcome_prior=0.5, n_particles=8, smc_moves=1)
    rng = np.random.default_rng(0)
    post = prior_posterior(d, cfg, rng)
    q = select_query(d, cfg, "random", post, rng)
    assert post.outcome is not None and post.outcome_probability == pytest.approx(0.5)
    _, la = reweight_rewards(d, cfg, post.outcome, [q], ["A"], session_rng(1, 0, "predictive"))
    _, lb = reweight_rewards(d, cfg, post.outcome, [q], ["B"], session_rng(1, 0, "predictive"))
    assert np.exp(la) + np.exp(lb) == pytest.approx(1.0, abs=1e-12)
    paper = np.exp(answer_log_likelihood(d, cfg, post.samples, q, "A",
                                         session_rng(1, 0, "reweight"),
                                         post.response_noise(cfg))).mean()
    assert probability_of_a(d, cfg, post, q, 1, 0) == pytest.approx(
        0.5 * paper + 0.5 * np.exp(la), abs=1e-12)
    only = replace(cfg, outcome_prior=1.0)
    assert probability_of_a(d, only, post, q, 1, 0) == pytest.approx(np.exp(la), abs=1e-12)

"""The outcome response model (``core.outcome``), its planner (``core.planning``) and the mixture
of the two models of a person (``core.mixture``), against exact enumeration and closed forms."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.special import logsumexp, ndtr

from core.domains import builtin_domain
from core.expert import AutomatedExpert, judged_values
from core.learner import LearnerConfig, Query, prior_posterior, select_query, update_posterior
from core.mixture import MAX_LOG_ODDS, prior_log_odds
from core.model import Posterior, RewardPosterior
from core.outcome import (
    basis_names,
    measure_contrast_scale,
    outcome_log_likelihood,
    query_contrasts,
    reward_prior,
    reweight_rewards,
    run_basis,
    sequential_update,
    step_basis,
    update_rewards,
)
from core.planning import plan
from core.protocol import provisional_query, target_and_uniform_returns
from core.rollout import episode_returns
from core.selectors import bald_scores, ebc_scores
from tests.tiny_domain import LineWalk


def _grid_posterior(contrasts, y, sd, lapse, half=15.0, n=401):
    """The exact posterior over a 2-D w by summing a grid: its mean, sd and log evidence."""
    g = np.linspace(-half, half, n)
    w = np.stack(np.meshgrid(g, g, indexing="ij"), -1).reshape(-1, 2)
    log_prior = -0.5 * (w**2).sum(1) / sd**2 - np.log(2 * np.pi * sd**2)
    lp = outcome_log_likelihood(w, contrasts, y, lapse) + log_prior
    log_z = float(logsumexp(lp) + 2 * np.log(g[1] - g[0]))
    p = np.exp(lp - lp.max())
    p /= p.sum()
    mean = p @ w
    return mean, np.sqrt(p @ (w - mean) ** 2), log_z


def test_the_reward_posterior_and_its_evidence_are_the_exact_ones():
    """SMC over w, one answer at a time, against the grid: mean, spread and log evidence of 10
    answers (one of them "equal") with a lapse."""
    rng = np.random.default_rng(1)
    contrasts = rng.normal(0.0, 0.6, (10, 2))
    p = 0.025 + 0.95 * ndtr(contrasts @ np.array([2.0, -1.0]))
    y = (rng.random(10) < p).astype(float)
    y[3] = 0.5
    config = LearnerConfig(smc=True, outcome_prior=1.0, outcome_particles=4000, lapse=0.05)
    start = RewardPosterior(weights=3.0 * rng.standard_normal((4000, 2)), log_evidence=0.0,
                            n_answers=0, step_size=1.0)
    post = sequential_update(contrasts, y, 0, start, config, rng)
    mean, sd, log_z = _grid_posterior(contrasts, y, config.outcome_prior_sd, config.lapse)
    assert np.allclose(post.weights.mean(0), mean, atol=0.15)
    assert np.allclose(post.weights.std(0), sd, rtol=0.08)
    assert post.log_evidence == pytest.approx(log_z, abs=0.08)
    # continuing from the first 6 answers gives the same posterior as all 10 at once
    half = sequential_update(contrasts[:6], y[:6], 0, start, config, np.random.default_rng(2))
    rest = sequential_update(contrasts, y, 6, half, config, np.random.default_rng(3))
    assert rest.log_evidence == pytest.approx(log_z, abs=0.08)
    assert np.allclose(rest.weights.mean(0), mean, atol=0.15)


def test_whether_a_person_looks_ahead_is_inferred_exactly():
    """The form h (shown steps or whole episodes) as a latent of the particles: SMC with flip
    moves against the grid over w for each form: the posterior probability of looking ahead,
    the mean of w and the evidence of the model with both forms, a priori P(ahead) = 0.3."""
    rng = np.random.default_rng(4)
    shown = rng.normal(0.0, 0.6, (12, 2))
    ahead = shown + rng.normal(0.0, 0.8, (12, 2))  # where the runs lead differs from the shown
    y = (rng.random(12) < ndtr(ahead @ np.array([2.0, -1.0]))).astype(float)
    config = LearnerConfig(smc=True, outcome_prior=1.0, outcome_particles=4000, lapse=0.05,
                           outcome_ahead_prior=0.3)
    start = RewardPosterior(weights=3.0 * rng.standard_normal((4000, 2)), log_evidence=0.0,
                            n_answers=0, step_size=1.0, ahead=rng.random(4000) < 0.3,
                            ahead_contrasts=np.zeros((0, 2)))
    post = sequential_update(shown, y, 0, start, config, rng, ahead_contrasts=ahead)
    mean_s, _, z_s = _grid_posterior(shown, y, config.outcome_prior_sd, config.lapse)
    mean_a, _, z_a = _grid_posterior(ahead, y, config.outcome_prior_sd, config.lapse)
    log_z = float(np.logaddexp(np.log(0.7) + z_s, np.log(0.3) + z_a))
    p_ahead = float(np.exp(np.log(0.3) + z_a - log_z))
    assert 0.1 < p_ahead < 0.9  # the case is not decided by the prior or by the data alone
    assert post.ahead_probability == pytest.approx(p_ahead, abs=0.05)
    assert post.log_evidence == pytest.approx(log_z, abs=0.1)
    for form, mean in ((True, mean_a), (False, mean_s)):
        assert np.allclose(post.weights[post.ahead == form].mean(0), mean, atol=0.25)
    assert np.array_equal(RewardPosterior.from_dict(json.loads(json.dumps(post.to_dict()))).ahead,
                          post.ahead)


def test_a_look_ahead_contrast_continues_each_runs_own_policy():
    """On the line walk, a policy that always steps right continued from the end of its shown
    run: Ψ_ahead is the mean of ψ over the whole episode, the K shown steps and then T − K more
    of the same walk (exactly: the walk is deterministic)."""
    from core.outcome import ahead_query_contrasts

    d = LineWalk()
    right = np.zeros(d.theta_shape)
    right[1, 0] = 50.0  # π(right | s) ≈ 1 on the bias feature; −right: π(left | s) ≈ 1
    q = _line_query(d, [1, 1, 1], [0, 0, 0])
    q = Query(q.start, q.states, q.actions, np.stack([right, -right]))
    c = ahead_query_contrasts(d, [q], 2, np.random.default_rng(0))
    xs_a = np.arange(1, d.T + 1, dtype=float)  # states reached along the whole episode
    xs_b = -xs_a
    psi = lambda xs: np.array([xs.mean(), (xs ** 2 / 4).mean(), 0.0])  # noqa: E731
    expected = (psi(xs_a) - psi(xs_b)) / d.reward_basis_scale
    assert np.allclose(c[0], expected)


@pytest.mark.parametrize("judge, looks_ahead", [("progress_ahead", True), ("progress", False)])
def test_the_answers_tell_a_person_who_looks_ahead_from_one_who_does_not(judge, looks_ahead):
    """Mountain Car, 12 Random queries answered by a judge of the swing's energy over the shown
    steps or over each run's whole episode: the posterior probability of looking ahead goes
    the judge's way (prior ½: over K = 10 steps a policy that pumps and one that coasts look
    alike, over the episode they do not)."""
    from core.selectors import RandomSelector

    d = builtin_domain("mountain_car")
    config = LearnerConfig.for_domain(d, outcome_prior=1.0, outcome_ahead_prior=0.5,
                                      outcome_particles=256)
    rng = np.random.default_rng(0)
    selector, expert = RandomSelector(d, config), AutomatedExpert(d, config, judge)
    queries = [selector.select(None, rng) for _ in range(12)]
    choices = [expert.answer(q, rng) for q in queries]
    post = update_rewards(d, config, queries, choices, reward_prior(d, config, rng), rng)
    assert post.ahead_probability > 0.9 if looks_ahead else post.ahead_probability < 0.1
    assert post.ahead_contrasts.shape == (12, len(basis_names(d)))
    # a looking-ahead particle's reward, as the planner reads it, is in the shown units
    i = int(np.argmax(post.ahead)) if looks_ahead else int(np.argmin(post.ahead))
    scale = post.ahead_units if looks_ahead else 1.0
    assert np.allclose(post.reward_weights[i], post.weights[i] / scale)


def test_equal_is_half_an_answer_each_way_and_skip_is_none():
    w = np.random.default_rng(0).normal(size=(5, 2))
    c = np.array([[0.3, -0.7]])
    a, b = (outcome_log_likelihood(w, c, np.array([v])) for v in (1.0, 0.0))
    assert np.allclose(outcome_log_likelihood(w, c, np.array([0.5])), 0.5 * (a + b))
    d = LineWalk()
    q = _line_query(d, [1, 1, 1], [0, 0, 0])
    config = LearnerConfig(smc=True, outcome_prior=1.0, outcome_particles=64)
    rng = np.random.default_rng(0)
    prior = RewardPosterior(weights=rng.normal(size=(64, 3)), log_evidence=0.0, n_answers=0,
                            step_size=1.0)
    skipped = update_rewards(d, config, [q], ["skip"], prior, rng)
    assert skipped.n_answers == 1 and skipped.log_evidence == 0.0
    assert np.array_equal(skipped.weights, prior.weights)


def _line_query(d: LineWalk, a: list[int], b: list[int], x0: float = 0.0) -> Query:
    """A query of the line walk whose runs take the actions ``a`` and ``b`` from ``x0``."""
    runs = []
    for acts in (a, b):
        xs = [x0]
        for act in acts:
            xs.append(xs[-1] + (2 * act - 1))
        runs.append(np.array(xs)[:, None])
    return Query(np.array([x0]), np.stack(runs), np.array([a, b]), np.zeros((2, 2, 2)))


def test_a_runs_partial_return_counts_each_shown_step_and_its_end():
    """Ψ is the mean over the K steps of ψ of the state reached, and a step spent absorbed
    counts as ψ of the state it is frozen in plus the unit ``absorbed`` term (Cart-Pole: a
    pole that falls at step 2)."""
    d = LineWalk()
    q = _line_query(d, [1, 1, 0], [0, 0, 0])
    psi = run_basis(d, q.states, q.actions, scaled=False)
    assert basis_names(d) == ("position", "position_sq", "absorbed")
    assert np.allclose(psi[0], [(1 + 2 + 1) / 3, (1 + 4 + 1) / 12, 0.0])
    assert np.allclose(run_basis(d, q.states, q.actions), psi / d.reward_basis_scale)
    assert np.allclose(query_contrasts(d, [q])[0], (psi[0] - psi[1]) / d.reward_basis_scale)
    cp = builtin_domain("cart_pole")
    s = np.array([[0.0, 0.0, 0.18, 1.0], [0.0, 0.0, 0.2, 1.0], [0.0, 0.0, 0.22, 1.0],
                  [0.0, 0.0, 0.22, 1.0]])
    psi = run_basis(cp, s, np.array([1, 1, -1]), scaled=False)
    live = [cp.reward_basis(s[t : t + 1], np.array([1]), s[t + 1 : t + 2])[0] for t in (0, 1)]
    frozen = cp.reward_basis(s[2:3], np.array([-1]), s[2:3])[0]
    assert np.allclose(psi[:-1], (live[0] + live[1] + frozen) / 3)
    assert psi[-1] == pytest.approx(1 / 3)
    garbage = np.full((1, 4), 99.0)  # a dead system's "next state" is never read
    assert np.allclose(step_basis(cp, s[2:3], np.array([-1]), garbage, scaled=False)[0],
                       [*frozen, 1.0])
    with pytest.raises(ValueError, match="does not declare"):
        LearnerConfig.for_domain(_NoBasis(), outcome_prior=0.5)


@pytest.mark.parametrize("name", ["mountain_car", "cart_pole", "acrobot", "bicycle"])
def test_the_declared_contrast_scales_are_what_they_measure(name):
    d = builtin_domain(name)
    measured = measure_contrast_scale(d, n_queries=256 if name == "bicycle" else 4096, seed=1)
    assert np.allclose(d.reward_basis_scale, measured, rtol=0.25)


class _NoBasis(LineWalk):
    name = "no_basis"
    reward_basis_names = ()


def test_the_planner_finds_a_policy_as_good_as_the_target_on_the_true_reward():
    """Mountain Car's reward, −1 per step until the goal, is 1 on the absorbed term up to a
    constant: the policy the planner finds for it reaches the target's return."""
    d = builtin_domain("mountain_car")
    config = LearnerConfig.for_domain(d, outcome_prior=1.0)
    w = np.zeros(len(basis_names(d)))
    w[-1] = 1.0
    rng = np.random.default_rng(0)
    rewards = RewardPosterior(weights=np.tile(w, (32, 1)), log_evidence=0.0, n_answers=0,
                              step_size=1.0)
    for _ in range(6):  # a plan per answer, each warm-started from the last
        rewards = plan(d, config, rewards, rng)
    target, uniform = target_and_uniform_returns(d, 50, np.random.default_rng(1)).mean(1)
    got = episode_returns(d, rewards.policy, 50, np.random.default_rng(2)).mean()
    assert (got - uniform) / (target - uniform) > 0.9
    assert rewards.plans.shape == (config.plan_draws, *d.theta_shape)
    assert len(rewards.population) == len(rewards.population_basis)


def test_a_mixture_posterior_round_trips_through_json_and_reports_the_likelier_model():
    d = builtin_domain("mountain_car")
    config = LearnerConfig.for_domain(d, outcome_prior=0.5, plan_iterations=1)
    rng = np.random.default_rng(0)
    post = prior_posterior(d, config, rng)
    assert post.outcome_probability == pytest.approx(0.5)
    q = select_query(d, config, "ebc", post, rng)
    post = update_posterior(d, config, [q], ["A"], post, rng)
    again = Posterior.from_dict(json.loads(json.dumps(post.to_dict(), allow_nan=False)))
    assert again.outcome_probability == post.outcome_probability
    assert np.array_equal(again.outcome.weights, post.outcome.weights)
    assert np.array_equal(again.map_theta, post.map_theta)
    assert np.array_equal(post.map_theta, post.outcome.policy if post.judges_by_outcomes
                          else post.samples[int(np.argmax(post.log_post))])
    assert prior_log_odds(LearnerConfig(smc=True, outcome_prior=1.0)) == MAX_LOG_ODDS


def test_a_provisional_query_reweights_both_models():
    d = builtin_domain("mountain_car")
    config = LearnerConfig.for_domain(d, outcome_prior=0.5, plan_iterations=1)
    base = prior_posterior(d, config, np.random.default_rng(0))
    q = select_query(d, config, "ebc", base, np.random.default_rng(1))
    reweighted, query, log_liks = provisional_query(d, config, "ebc", 3, base, [q], ["B"])
    expected, dz = reweight_rewards(d, config, base.outcome, [q], ["B"],
                                    np.random.default_rng(0))
    assert reweighted.outcome.n_answers == 1
    assert reweighted.outcome.log_evidence == pytest.approx(dz)
    assert reweighted.outcome_log_odds != base.outcome_log_odds
    assert query.states.shape == q.states.shape


def test_the_mixtures_scores_weigh_each_models_draws_by_its_probability():
    """EBC over two models' draws is the paper's sum term by term, Σ_y P(y|D) Σ_s m_s
    |1 − P(y|q,s)/P(y|D)|, with each draw's mass m_s; BALD is the mutual information."""
    rng = np.random.default_rng(0)
    p = rng.random((6, 5))
    mass = np.array([0.3, 0.3, 0.1, 0.1, 0.1, 0.1])
    p_bar = mass @ p
    brute = sum(pd * (mass @ np.abs(1 - pq / pd)) for pd, pq in ((p_bar, p), (1 - p_bar, 1 - p)))
    assert np.allclose(ebc_scores(p, mass), brute)
    assert np.allclose(ebc_scores(p, np.full(6, 1 / 6)), ebc_scores(p))
    assert np.allclose(bald_scores(p, np.full(6, 1 / 6)), bald_scores(p))


@pytest.mark.parametrize("judge", ["reward", "progress", "reward_ahead", "progress_ahead"])
def test_the_judges_who_see_prefer_the_run_that_does_better(judge):
    """On the line walk, whose progress and reward are −|x|, a run that walks to 0 beats one
    that walks away, over the shown steps and (both runs' policies continued) beyond them."""
    d = LineWalk()
    toward, away = _line_query(d, [0, 0, 0], [1, 1, 1], x0=3.0).states
    q = Query(np.array([3.0]), np.stack([toward, away]), np.array([[0, 0, 0], [1, 1, 1]]),
              np.array([[[0.0, 5.0], [0.0, -5.0]], [[0.0, -5.0], [0.0, 5.0]]]))
    values = judged_values(d, judge, q, np.random.default_rng(0))
    assert values[0] > values[1]
    expert = AutomatedExpert(d, LearnerConfig(), judge)
    assert expert.answer(q, np.random.default_rng(0)) == "A"


@pytest.mark.parametrize("selector", ["random", "qbd", "ebc", "bald"])
def test_every_selector_lets_a_person_of_the_outcome_model_move_the_choice(selector):
    """A session of the mixture answered by a person of the outcome model, with each selector:
    after 12 answers the outcome model is the more probable, by the evidence the learner
    estimated itself, and it reports the outcome model's planned policy."""
    from core.outcome import OutcomePerson
    from core.protocol import automated_session

    d = builtin_domain("cart_pole")
    config = LearnerConfig.for_domain(d, outcome_prior=0.5, plan_iterations=1, plan_draws=2,
                                      plan_candidates=8, plan_elites=4, plan_episodes=1)
    w = np.zeros(len(basis_names(d)))
    w[basis_names(d).index("absorbed")] = -6.0  # a person who minds a fall, and nothing else
    *_, (_, final, _, _) = automated_session(d, config, selector, 5, 12,
                                             OutcomePerson(d, config, w))
    assert final.outcome.n_answers == 12
    assert final.outcome_probability > 0.5, final.outcome_probability
    assert final.judges_by_outcomes and np.array_equal(final.map_theta, final.outcome.policy)

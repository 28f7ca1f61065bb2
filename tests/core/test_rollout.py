"""core.rollout: shapes, determinism, absorbing terminals, score, sampling and bad input.

Mountain Car carries the exact checks (deterministic dynamics, a goal that can be reached or
started in); the shape and score contracts run on every closed-form domain of the paper.
"""

from __future__ import annotations

import numpy as np
import pytest

from core.domains import PAPER_DOMAINS, builtin_domain
from core.policy import probs, score
from core.rollout import Rollouts, episode_returns, rollout, trajectory_returns


@pytest.fixture(scope="module")
def mc():
    return builtin_domain("mountain_car")


def _thetas(domain, P: int, seed: int = 0, scale: float = 1.5) -> np.ndarray:
    return scale * np.random.default_rng(seed).normal(size=(P, *domain.theta_shape))


# ---- shapes -------------------------------------------------------------------------------


@pytest.mark.parametrize("name", PAPER_DOMAINS)
@pytest.mark.parametrize("P,Q,N", [(1, 1, 1), (3, 4, 5)])
def test_shape_contract(name: str, P: int, Q: int, N: int) -> None:
    d = builtin_domain(name)
    rng = np.random.default_rng(1)
    K = 7
    A, F = d.theta_shape
    S = d.state_dim
    starts = d.sample_query_start(Q, rng)
    for with_score in (False, True):
        r = rollout(d, _thetas(d, P), starts, N, K, rng, with_score=with_score)
        assert isinstance(r, Rollouts)
        assert r.states.shape == (P, Q, N, K + 1, S) and r.states.dtype == np.float64
        assert r.actions.shape == (P, Q, N, K) and r.actions.dtype == np.int64
        assert r.alive.shape == (P, Q, N, K)
        assert np.all((r.actions >= -1) & (r.actions < A))
        np.testing.assert_array_equal(
            r.states[..., 0, :], np.broadcast_to(starts[None, :, None], (P, Q, N, S))
        )
        if with_score:
            assert r.score is not None and r.score.shape == (P, Q, N, A, F)
        else:
            assert r.score is None


def test_single_theta_and_per_policy_starts(mc) -> None:
    rng = np.random.default_rng(2)
    r = rollout(mc, mc.target_theta, mc.sample_query_start(4, rng), 3, 5, rng, with_score=True)
    assert r.states.shape == (1, 4, 3, 6, 2) and r.score.shape == (1, 4, 3, 2, 8)
    own = mc.sample_query_start(2 * 4, rng).reshape(2, 4, 2)  # (P, Q, S): one set per policy
    r = rollout(mc, _thetas(mc, 2), own, 3, 5, rng)
    np.testing.assert_array_equal(r.states[:, :, :, 0], np.repeat(own[:, :, None], 3, axis=2))


def test_zero_steps(mc) -> None:
    rng = np.random.default_rng(3)
    r = rollout(mc, _thetas(mc, 2), mc.sample_query_start(3, rng), 4, 0, rng, with_score=True)
    assert r.states.shape == (2, 3, 4, 1, 2) and r.actions.shape == (2, 3, 4, 0)
    assert np.all(r.score == 0)


# ---- determinism --------------------------------------------------------------------------


@pytest.mark.parametrize("name", PAPER_DOMAINS)
def test_fixed_seed_gives_identical_rollouts(name: str) -> None:
    d = builtin_domain(name)
    starts = d.sample_query_start(5, np.random.default_rng(0))
    thetas = _thetas(d, 3)
    a = rollout(d, thetas, starts, 4, 6, np.random.default_rng(42), with_score=True)
    b = rollout(d, thetas, starts, 4, 6, np.random.default_rng(42), with_score=True)
    c = rollout(d, thetas, starts, 4, 6, np.random.default_rng(43), with_score=True)
    for x, y in ((a.states, b.states), (a.actions, b.actions), (a.score, b.score)):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.actions, c.actions)


# ---- dynamics, absorbing terminals and score ----------------------------------------------


def _near_goal_starts() -> np.ndarray:
    # at the goal (terminal from the start), just below it moving right (terminal within a few
    # steps for most action sequences), and in the valley (never terminal within 10 steps)
    return np.array([[0.5, 0.0], [0.55, -0.02], [0.46, 0.03], [0.40, 0.05], [-0.5, 0.0]])


def test_states_follow_the_domain_step_while_live(mc) -> None:
    r = rollout(mc, _thetas(mc, 3), _near_goal_starts(), 20, 10, np.random.default_rng(4))
    s, a = r.states.reshape(-1, 11, 2), r.actions.reshape(-1, 10)
    for k in range(10):
        live = a[:, k] >= 0
        expected = mc.step(s[live, k], a[live, k], np.random.default_rng(0))
        np.testing.assert_array_equal(s[live, k + 1], expected)


def test_terminal_states_are_absorbing(mc) -> None:
    r = rollout(
        mc, _thetas(mc, 3), _near_goal_starts(), 20, 10, np.random.default_rng(5), with_score=True
    )
    s, a = r.states.reshape(-1, 11, 2), r.actions.reshape(-1, 10)
    term = mc.terminal(s.reshape(-1, 2)).reshape(-1, 11)
    # rows that reach the goal mid-way, rows terminal from the start, and rows that never do
    first = np.where(term.any(axis=1), term.argmax(axis=1), 11)
    assert np.any(first == 0) and np.any((first > 0) & (first <= 10)) and np.any(first == 11)
    for i, t in enumerate(first):
        assert np.all(a[i, :t] >= 0), "a live step must record its action"
        assert np.all(a[i, t:] == -1), "steps from a terminal state must record -1"
        np.testing.assert_array_equal(s[i, t:], np.broadcast_to(s[i, min(t, 10)], s[i, t:].shape))
    # a rollout that starts terminal takes no step, so it carries no score at all
    sc = r.score.reshape(-1, *mc.theta_shape)
    assert np.all(sc[first == 0] == 0)
    assert np.any(sc[first > 0] != 0)


@pytest.mark.parametrize("name", PAPER_DOMAINS)
def test_score_is_the_sum_of_policy_scores_over_live_steps(name: str) -> None:
    d = builtin_domain(name)
    P, Q, N, K = 2, 3, 4, 8
    rng = np.random.default_rng(6)
    thetas = _thetas(d, P, scale=3.0)
    starts = _near_goal_starts() if name == "mountain_car" else d.sample_query_start(Q, rng)
    Q = len(starts)
    r = rollout(d, thetas, starts, N, K, rng, with_score=True)
    expected = np.zeros_like(r.score)
    for p in range(P):
        s = r.states[p, ..., :K, :].reshape(-1, d.state_dim)  # (Q N K, S)
        a = r.actions[p].reshape(-1)
        g = score(d.features(s), np.maximum(a, 0), thetas[p])  # (Q N K, A, F)
        g[a < 0] = 0.0  # absorbed steps contribute nothing
        expected[p] = g.reshape(Q, N, K, *d.theta_shape).sum(axis=2)
    np.testing.assert_allclose(r.score, expected, rtol=1e-10, atol=1e-10)


def test_score_with_large_batches_summed_block_by_block(mc) -> None:
    # R = 5 x 700 systems per policy: the score's product buffer then holds one policy at a time
    P, K = 3, 6
    thetas = _thetas(mc, P, seed=13, scale=3.0)
    r = rollout(mc, thetas, _near_goal_starts(), 700, K, np.random.default_rng(14), with_score=True)
    for p in range(P):
        s = r.states[p, ..., :K, :].reshape(-1, 2)
        a = r.actions[p].reshape(-1)
        g = score(mc.features(s), np.maximum(a, 0), thetas[p])
        g[a < 0] = 0.0
        expected = g.reshape(5, 700, K, 2, 8).sum(axis=2)
        np.testing.assert_allclose(r.score[p], expected, rtol=1e-10, atol=1e-10)


def test_first_actions_follow_the_policy_probabilities(mc) -> None:
    # 40 000 rollouts of one policy from two start states: the frequency of a_0 must match
    # π(·|s_0, θ) within 5 binomial standard errors
    theta = _thetas(mc, 1, seed=7, scale=0.5)
    starts = np.array([[-0.5, 0.01], [0.1, -0.03]])
    n = 40_000
    r = rollout(mc, theta, starts, n, 1, np.random.default_rng(8))
    p1 = probs(mc.features(starts), theta[0])[:, 1]
    freq = (r.actions[0, :, :, 0] == 1).mean(axis=1)
    assert np.all(np.abs(freq - p1) < 5 * np.sqrt(p1 * (1 - p1) / n)), (freq, p1)


def test_feature_major_features_give_the_same_rollouts(mc) -> None:
    # rollout takes a copy-free view when a domain builds φ feature-major; same numbers either way
    class FeatureMajorMC(type(mc)):
        def features(self, states: np.ndarray) -> np.ndarray:
            return np.asfortranarray(super().features(states))

    fm = FeatureMajorMC()
    assert fm.features(np.zeros((3, 2))).T.flags.c_contiguous
    thetas, starts = _thetas(mc, 3), _near_goal_starts()
    a = rollout(mc, thetas, starts, 6, 10, np.random.default_rng(12), with_score=True)
    b = rollout(fm, thetas, starts, 6, 10, np.random.default_rng(12), with_score=True)
    np.testing.assert_array_equal(a.states, b.states)
    np.testing.assert_array_equal(a.actions, b.actions)
    np.testing.assert_allclose(a.score, b.score, rtol=1e-12, atol=1e-12)


# ---- bad input ----------------------------------------------------------------------------


def test_bad_input_is_refused_naming_the_value(mc) -> None:
    rng = np.random.default_rng(9)
    theta = mc.target_theta
    starts = mc.sample_query_start(3, rng)
    with pytest.raises(ValueError, match=r"thetas.*\(3, 8\)"):
        rollout(mc, np.zeros((3, 8)), starts, 2, 5, rng)
    with pytest.raises(ValueError, match=r"thetas.*\(2, 2, 2, 8\)"):
        rollout(mc, np.zeros((2, 2, 2, 8)), starts, 2, 5, rng)
    with pytest.raises(ValueError, match="thetas must be finite"):
        rollout(mc, np.full((2, 8), np.inf), starts, 2, 5, rng)
    with pytest.raises(ValueError, match=r"\(n, 2\), got \(3, 3\)"):
        rollout(mc, theta, np.zeros((3, 3)), 2, 5, rng)
    with pytest.raises(ValueError, match=r"starts must be .*got \(6,\)"):
        rollout(mc, theta, np.zeros(6), 2, 5, rng)
    with pytest.raises(ValueError, match=r"P=2.*got \(3, 4, 2\)"):
        rollout(mc, np.zeros((2, 2, 8)), np.zeros((3, 4, 2)), 2, 5, rng)
    with pytest.raises(ValueError, match=r"finite, got \[nan, 0.0\]"):
        rollout(mc, theta, np.array([[-0.5, 0.0], [np.nan, 0.0]]), 2, 5, rng)
    for bad in (0, -3, 2.5, True):
        with pytest.raises(ValueError, match=rf"n_samples must be an integer >= 1, got {bad!r}"):
            rollout(mc, theta, starts, bad, 5, rng)
    with pytest.raises(ValueError, match="steps must be an integer >= 0, got -1"):
        rollout(mc, theta, starts, 2, -1, rng)


# ---- episode returns ----------------------------------------------------------------------


def test_episode_returns_equal_minus_live_steps_of_the_same_rollouts(mc) -> None:
    # episode_returns and rollout draw from the generator in the same order (starts, then per
    # step one uniform per system and the domain's step), so the same seed replays the same
    # episodes; Mountain Car pays -1 per live step and 0 once at the goal.
    thetas = np.stack([mc.target_theta, np.zeros(mc.theta_shape)])
    H, n = 300, 64
    ret = episode_returns(mc, thetas, n, np.random.default_rng(10), horizon=H)
    assert ret.shape == (2, n)
    rng = np.random.default_rng(10)
    starts = mc.sample_start(2 * n, rng).reshape(2, n, 2)
    r = rollout(mc, thetas, starts, 1, H, rng)
    np.testing.assert_array_equal(ret, -r.alive.sum(axis=-1)[:, :, 0].astype(float))
    # the target policy reaches the goal within 300 steps nearly always, uniform random never
    assert np.mean(ret[0] > -H) > 0.9 and np.all(ret[1] == -H)


def test_episode_returns_bad_input(mc) -> None:
    rng = np.random.default_rng(11)
    with pytest.raises(ValueError, match="n_episodes must be an integer >= 1, got 0"):
        episode_returns(mc, mc.target_theta, 0, rng)
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        episode_returns(mc, mc.target_theta, 3, rng, horizon=0)
    with pytest.raises(ValueError, match="thetas"):
        episode_returns(mc, np.zeros((8, 2)), 3, rng)


@pytest.mark.parametrize("name", ["cart_pole", "acrobot", "bicycle"])
def test_trajectory_returns_of_stored_rollouts_are_their_episode_returns(name: str) -> None:
    # the same episodes replayed by rollout (see the test above) and scored afterwards: the
    # accounting of falls (a penalty, then terminal_reward per absorbed step) must agree
    dom = builtin_domain(name)
    thetas = np.stack([dom.target_theta, np.zeros(dom.theta_shape)])
    H, n = min(dom.K, 200), 16
    ret = episode_returns(dom, thetas, n, np.random.default_rng(12), horizon=H)
    rng = np.random.default_rng(12)
    starts = dom.sample_start(2 * n, rng).reshape(2, n, dom.state_dim)
    r = rollout(dom, thetas, starts, 1, H, rng)
    got = trajectory_returns(dom, r.states[:, :, 0], r.actions[:, :, 0])
    np.testing.assert_allclose(got, ret, rtol=1e-12, atol=1e-9)
    # step by step, by hand, for one trajectory that ends absorbed, if there is one
    fell = np.argwhere(~r.alive[:, :, 0].all(axis=-1))
    if len(fell):
        p, q = fell[0]
        s, a = r.states[p, q, 0], r.actions[p, q, 0]
        total = sum(float(dom.reward(s[k : k + 1], s[k + 1 : k + 2])[0]) if a[k] >= 0
                    else float(dom.terminal_reward(s[k : k + 1])[0]) for k in range(H))
        assert got[p, q] == pytest.approx(total)
    with pytest.raises(ValueError, match="disagree"):
        trajectory_returns(dom, r.states[:, :, 0, :-1], r.actions[:, :, 0])

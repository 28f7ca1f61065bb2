"""Gymnasium environments as domains (``core.domains.gym_adapter``, ``app.domains``): the
adapter steps as Gymnasium does, both runs of a query start from one state, replays rebuild the
stored runs, targets come from files, bad names are clear errors, and the learner learns."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")
import gymnasium  # noqa: E402

from app import domains as app_domains  # noqa: E402
from app.domains import GYMNASIUM_TARGETS, check_domain, domain_names, get_domain  # noqa: E402
from core.domains.cart_pole import CartPole, gymnasium_target_weights  # noqa: E402
from core.domains.gym_adapter import GymnasiumDomain  # noqa: E402
from core.protocol import target_and_uniform_returns  # noqa: E402
from core.rollout import episode_returns, rollout  # noqa: E402
from tests.learning_support import normalised_map_returns  # noqa: E402
from tests.sessions_support import client  # noqa: E402


@pytest.fixture
def fresh_domains(monkeypatch, tmp_path):
    """``app.domains`` with its Gymnasium cache emptied, and a targets folder of our own."""
    monkeypatch.setenv("TPQ_GYMNASIUM_TARGETS", str(tmp_path))
    app_domains._gymnasium.cache_clear()
    yield tmp_path
    app_domains._gymnasium.cache_clear()


def test_cart_pole_v1_steps_as_gymnasium_and_as_tpqs_own_cart_pole():
    """Rollouts through Gymnasium's vectorised CartPole equal a single CartPoleEnv stepped by
    hand with the same actions from the same state, and tpq's Cart-Pole with push left / right."""
    d = GymnasiumDomain("CartPole-v1", target_weights=gymnasium_target_weights())
    assert d.start_mode == "state" and d.vectorised and not d.stateful
    rng = np.random.default_rng(3)
    starts = d.sample_query_start(6, rng)
    thetas = np.stack([d.target_theta, np.zeros(d.theta_shape)])
    r = rollout(d, thetas, starts, 2, d.K, rng)
    states = r.states.reshape(-1, d.K + 1, d.state_dim)
    actions = r.actions.reshape(-1, d.K)
    env = gymnasium.make("CartPole-v1").unwrapped
    own = CartPole()
    checked = 0
    for s, a in zip(states, actions, strict=True):
        env.reset(seed=0)
        env.state = s[0, 7:].copy()
        x = s[0, 7:][None].copy()
        for k in range(d.K):
            if a[k] < 0:
                assert np.array_equal(s[k + 1], s[k])  # absorbed: frozen
                continue
            obs, reward, term, _, _ = env.step(int(a[k]))
            np.testing.assert_allclose(s[k + 1, 7:], env.state, rtol=0, atol=1e-12)
            np.testing.assert_allclose(s[k + 1, :4], obs, rtol=0, atol=0)
            assert s[k + 1, 4] == reward and bool(s[k + 1, 5]) == term and s[k + 1, 6] == a[k]
            x = own.step(x, np.array([2 * a[k]]), rng)  # 0 -> push_left, 1 -> push_right
            np.testing.assert_allclose(x[0], env.state, rtol=0, atol=1e-9)
            checked += 1
    assert checked > 100
    # the episode's accounting is Gymnasium's: +1 per step until the pole falls, at most T
    returns = episode_returns(d, d.target_theta, 5, np.random.default_rng(0))
    np.testing.assert_array_equal(returns, 500.0)


def test_the_bundled_cart_pole_v1_target_is_tpqs_own_mapped():
    note = json.loads((GYMNASIUM_TARGETS / "CartPole-v1.json").read_text())
    np.testing.assert_array_equal(note["weights"], gymnasium_target_weights())
    d = get_domain("gymnasium:CartPole-v1")
    # on a state, the logit difference (right − left) is 2β u of tpq's target
    s = d.sample_query_start(4, np.random.default_rng(0))
    z = d.features(s) @ d.target_theta.T
    u = s[:, :4] @ np.array([0.5, 1.0, 10.0, 1.5])
    np.testing.assert_allclose(z[:, 1] - z[:, 0], 2 * CartPole.target_gain * u, rtol=1e-9)


@pytest.mark.slow
def test_lunar_lander_starts_from_its_seed_and_replays_the_stored_runs():
    """Box2D has no state setter: a start is a reset seed and seeded warm-up steps; the same
    start and random numbers give the same runs, a replay rebuilds every stored observation,
    and a stored run that the environment would not produce is refused."""
    pytest.importorskip("Box2D")
    d = get_domain("gymnasium:LunarLander-v3")
    assert d.start_mode == "seed" and d.stateful and not d.vectorised
    starts = d.sample_query_start(3, np.random.default_rng(5))
    assert (starts[:, -1] > 0).any()  # some starts are warmed up
    env = gymnasium.make("LunarLander-v3").unwrapped
    for row in starts:
        obs, _ = env.reset(seed=int(row[-2]))
        for a in np.random.default_rng(int(row[-2])).integers(0, 4, int(row[-1])):
            obs = env.step(int(a))[0]
        np.testing.assert_array_equal(row[:8], obs)
    thetas = np.stack([d.target_theta, np.zeros(d.theta_shape)])
    one = rollout(d, thetas, starts, 2, d.K, np.random.default_rng(9))
    two = rollout(d, thetas, starts, 2, d.K, np.random.default_rng(9))
    np.testing.assert_array_equal(one.states, two.states)
    run = one.states[0, 0, 0]
    frames = d.render_frames(run)
    assert frames.shape == (d.K + 1, 200, 300, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[-1])
    # a run that ends (uniform random crashes) is drawn to its end, then held
    crashed = one.states[1].reshape(-1, d.K + 1, d.state_dim)
    ends = [np.flatnonzero(s[:, 9] > 0.5) for s in crashed]
    i = next(j for j, e in enumerate(ends) if len(e) and e[0] < d.K)
    held = d.render_frames(crashed[i])
    assert all(np.array_equal(held[ends[i][0]], f) for f in held[ends[i][0]:])
    forged = run.copy()
    forged[10, 0] += 0.5
    with pytest.raises(ValueError, match="departs from the stored run at step 10"):
        d.render_frames(forged)
    with pytest.raises(ValueError, match="steps only within a rollout"):
        d.step(run[:1], np.array([0]), np.random.default_rng(0))


@pytest.mark.slow
def test_a_users_feature_function_takes_its_weights_as_they_are():
    def quadratic(obs: np.ndarray) -> np.ndarray:
        return np.concatenate([np.ones((len(obs), 1)), obs, obs**2], axis=1)

    w = np.zeros((2, 9))
    w[:, :5] = gymnasium_target_weights()  # no weight on the squares
    d = GymnasiumDomain("CartPole-v1", features=quadratic, target_weights=w, name="my_cart_pole")
    assert d.name == "my_cart_pole" and d.theta_shape == (2, 9)
    np.testing.assert_array_equal(d.target_theta, w)
    s = d.sample_query_start(3, np.random.default_rng(0))
    np.testing.assert_allclose(d.features(s), quadratic(s[:, :4]))
    assert np.all(d.feature_scale[1:] != 1.0)  # measured on the user's features
    r = episode_returns(d, d.target_theta, 4, np.random.default_rng(0))
    np.testing.assert_array_equal(r, 500.0)


def test_bad_environments_and_target_files_are_named(fresh_domains):
    with pytest.raises(ValueError, match="no Gymnasium environment 'Nope-v0'"):
        check_domain("gymnasium:Nope-v0")
    with pytest.raises(ValueError, match=r"must be \(A, 1 \+ O\) = \(3, 7\)"):
        GymnasiumDomain("Acrobot-v1", target_weights=np.zeros((3, 6)))
    d = get_domain("gymnasium:Acrobot-v1")
    assert not d.has_target and "gymnasium:Acrobot-v1" not in domain_names()
    with pytest.raises(ValueError, match="has no target policy"):
        d.target_theta  # noqa: B018
    (fresh_domains / "Acrobot-v1.json").write_text("{\"weights\": 3}")
    app_domains._gymnasium.cache_clear()
    with pytest.raises(ValueError, match="target weights for gymnasium:Acrobot-v1 must be"):
        get_domain("gymnasium:Acrobot-v1")
    (fresh_domains / "Acrobot-v1.json").write_text("not json")
    app_domains._gymnasium.cache_clear()
    with pytest.raises(ValueError, match="Acrobot-v1.json is not"):
        get_domain("gymnasium:Acrobot-v1")
    # listed (it has a file), and the listing says what is wrong with it
    with client(fresh_domains / "app") as c:
        listing = c.get("/api/v1/domains").json()
    assert "Acrobot-v1.json is not" in listing["unusable"]["gymnasium:Acrobot-v1"]
    assert "gymnasium:CartPole-v1" in [d["name"] for d in listing["domains"]]


def test_a_users_target_file_comes_first_and_offers_the_environment(fresh_domains):
    w = np.zeros((3, 7))
    w[0, 6], w[2, 6] = -2.0, 2.0  # torque with the second link's angular velocity
    (fresh_domains / "Acrobot-v1.json").write_text(json.dumps({"weights": w.tolist()}))
    assert "gymnasium:Acrobot-v1" in domain_names()
    d = get_domain("gymnasium:Acrobot-v1")
    np.testing.assert_allclose(d.target_theta, w * np.concatenate([[1.0], d.obs_scale]))
    ret = target_and_uniform_returns(d, 10, np.random.default_rng(0)).mean(axis=1)
    assert ret[0] > ret[1] + 100  # the pumping target swings up where uniform random does not


@pytest.mark.slow
def test_the_api_lists_gymnasium_domains_and_refuses_what_they_cannot_do(tmp_path):
    with client(tmp_path) as c:
        _api_checks(c)


def _api_checks(client) -> None:
    listing = client.get("/api/v1/domains").json()["domains"]
    cp = next(d for d in listing if d["name"] == "gymnasium:CartPole-v1")
    assert cp["origin"].startswith("gymnasium ") and cp["start_mode"] == "state"
    assert cp["has_target"] and cp["action_names"] == ["push_left", "push_right"]
    pendulum = next(d for d in listing if d["name"] == "gymnasium:Pendulum-v1")
    assert pendulum["has_target"] and pendulum["action_names"] == ["torque"]
    r = client.post("/api/v1/sessions", json={"domain": "gymnasium:Pendulum-v1",
                                               "selector": "bald", "max_queries": 3})
    assert r.status_code == 422 and "continuous actions" in r.text
    r = client.post("/api/v1/sessions", json={"domain": "gymnasium:Acrobot-v1",
                                               "expert": "automated", "max_queries": 3})
    assert r.status_code == 422 and "has none" in r.text
    r = client.post("/api/v1/sessions", json={"domain": "gymnasium:Acrobot-v1", "max_queries": 3})
    assert r.status_code == 201, r.text


@pytest.mark.slow
def test_ebc_teaches_gymnasium_cart_pole_in_30_queries():
    """The automated expert with tpq's own Cart-Pole target (mapped) teaches CartPole-v1:
    the MAP's return goes from about uniform's to the target's 500 (4 seeds measured: 1.0)."""
    before, after = normalised_map_returns("gymnasium:CartPole-v1", "ebc", 30, 0, (0, 30))
    assert before < 0.2 and after >= 0.9, (before, after)

"""Gymnasium environments with a Box action space (``core.domains.gym_adapter``): Gaussian
policies' rollouts step as Gymnasium itself steps, their score and the HMC surrogate's path
densities are the Gaussian's, the uniform baseline acts over the Box, and a policy file from a
Pendulum-v1 session returns in Gymnasium what tpq's evaluation returns, episode for episode;
its replays and its ONNX export (the clipped mean)."""

from __future__ import annotations

import json

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import tpq_policy  # noqa: E402
from app.cli import main  # noqa: E402
from app.domains import get_domain  # noqa: E402
from core.likelihood import ISLikelihood  # noqa: E402
from core.model import Query  # noqa: E402
from core.policy import gaussian_log_density, gaussian_score  # noqa: E402
from core.rollout import episode_returns, rollout  # noqa: E402
from tests.sessions_support import TINY, answer, client, current_query, db_url, new_session, poll  # noqa: E402

PENDULUM = "gymnasium:Pendulum-v1"


@pytest.fixture(scope="module")
def pendulum():
    return get_domain(PENDULUM)


def test_pendulum_is_a_box_domain_stepped_as_one_batch(pendulum):
    d = pendulum
    assert d.continuous and d.theta_shape == (1, 4) and d.vectorised and d.broadcast
    np.testing.assert_array_equal(d.action_box.low, [-2.0])
    np.testing.assert_array_equal(d.action_box.sd, [0.4])  # 0.1 of the range
    assert d.action_names == ("torque",) and d.reward_basis_names[-1] == "action_torque"


def test_rollouts_step_as_gymnasiums_own_pendulum_for_the_same_actions(pendulum):
    """The batch's states and rewards are, bit for bit, those of one live ``Pendulum-v1`` per
    run, started in the run's start state and given the run's actions clipped to the Box."""
    d = pendulum
    rng = np.random.default_rng(0)
    starts = d.sample_query_start(3, rng)
    thetas = rng.normal(size=(2, 1, 4)) * 3.0
    r = rollout(d, thetas, starts, 2, d.K, rng)
    assert r.actions.shape == (2, 3, 2, d.K, 1) and r.actions.dtype == np.float64
    assert np.any(np.abs(r.actions) > 2.0)  # some draws leave the Box and are clipped
    o, h = d.n_obs, d._hidden
    env = gym.make("Pendulum-v1").unwrapped
    for p, q, n in [(0, 0, 0), (1, 2, 1), (0, 1, 1)]:
        env.reset(seed=0)
        env.state = starts[q, h:].copy()
        for k in range(d.K):
            obs, rew, _, _, _ = env.step(np.clip(r.actions[p, q, n, k], -2.0, 2.0))
            row = r.states[p, q, n, k + 1]
            np.testing.assert_array_equal(row[:o], obs.astype(np.float64))
            assert row[o] == rew and row[h - 1] == np.clip(r.actions[p, q, n, k, 0], -2, 2)
            np.testing.assert_array_equal(row[h:], env.state)


def test_the_rollouts_score_is_the_sum_of_the_gaussian_scores_of_its_steps(pendulum):
    d = pendulum
    rng = np.random.default_rng(1)
    theta = rng.normal(size=(1, 4))
    r = rollout(d, theta, d.sample_query_start(2, rng), 3, 20, rng, with_score=True)
    for q, n in [(0, 0), (1, 2)]:
        phi = d.features(r.states[0, q, n, :-1])
        expected = gaussian_score(phi, r.actions[0, q, n], theta, d.action_box.sd).sum(axis=0)
        np.testing.assert_allclose(r.score[0, q, n], expected, rtol=1e-12, atol=1e-12)


def test_the_surrogates_path_densities_and_gradient_are_the_gaussians(pendulum):
    """HMC's surrogate (exact sufficient statistics): its log P(ξ|θ) differs between two θ by
    what the Gaussian densities of the stored steps say, and its gradient is the log
    likelihood's (central differences)."""
    d = pendulum
    rng = np.random.default_rng(2)
    starts = d.sample_query_start(3, rng)
    thetas = rng.normal(size=(2, 1, 4))
    queries = []
    for i in range(3):
        r = rollout(d, thetas, starts[i:i + 1], 1, 20, rng)
        queries.append(Query(starts[i], r.states[:, 0, 0], r.actions[:, 0, 0], thetas))
    refs = rng.normal(size=(3, 1, 4))
    # the rollouts the surrogate draws, drawn again from the same stream
    seed_rng = np.random.default_rng(3)
    surrogate = ISLikelihood(d, queries, np.array([1.0, 0.0, 0.5]), refs, 2, 1.0, seed_rng)
    again = rollout(d, refs, starts, 2, 20, np.random.default_rng(3))
    states = np.swapaxes(again.states, 0, 1).reshape(3 * 6, 21, -1)
    actions = np.swapaxes(again.actions, 0, 1).reshape(3 * 6, 20, 1)
    c = rng.normal(size=(2, 1, 4))
    got = surrogate._log_path_probs(c, with_pi=False)[0]  # (2, D·N)
    phi = d.features(states[:, :-1].reshape(-1, states.shape[-1]))
    exact = gaussian_log_density(phi, actions.reshape(-1, 1), c, d.action_box.sd)
    exact = exact.reshape(2, 18, 20).sum(axis=-1)
    np.testing.assert_allclose(got[0] - got[1], exact[0] - exact[1], rtol=1e-9, atol=1e-8)
    ll, grad = surrogate(c)
    eps = 1e-6
    for f in range(4):
        up, down = c.copy(), c.copy()
        up[:, 0, f] += eps
        down[:, 0, f] -= eps
        fd = (surrogate.log_likelihood(up) - surrogate.log_likelihood(down)) / (2 * eps)
        np.testing.assert_allclose(grad[:, 0, f], fd, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ll, surrogate.log_likelihood(c), rtol=1e-12)


def test_the_uniform_baseline_acts_uniformly_over_the_box_not_as_theta_zero(pendulum):
    d = pendulum
    zeros = np.zeros((2, 1, 4))
    r = rollout(d, zeros, d.sample_query_start(50, np.random.default_rng(4)), 1, d.K,
                np.random.default_rng(5), uniform=np.array([False, True]))
    gaussian, uniform = r.actions[0].reshape(-1), r.actions[1].reshape(-1)
    assert abs(gaussian.std() - 0.4) < 0.02  # θ = 0: N(0, 0.4²)
    assert uniform.min() >= -2.0 and uniform.max() <= 2.0
    assert abs(uniform.std() - 4.0 / np.sqrt(12.0)) < 0.05
    returns = episode_returns(d, zeros, 30, np.random.default_rng(6), uniform=np.array([False, True]))
    assert not np.array_equal(returns[0], returns[1])


@pytest.mark.slow
def test_a_pendulum_sessions_file_returns_in_gymnasium_what_tpq_evaluates(tmp_path, capsys):
    """A 3-query automated session (``tpq run``), its file: the loader's ``act`` returns a
    float array in the Box, and Gymnasium's own ``Pendulum-v1`` (``gym.make``, its time limit)
    stepped with it gives, episode for episode, tpq's evaluation of the same MAP (the same reset
    seed and the same normal per step)."""
    url = db_url(tmp_path)
    assert main(["run", "--domain", PENDULUM, "--selector", "random", "--queries", "3",
                 "--seed", "1", "--db", url]) == 0
    sid = capsys.readouterr().out.split("session ", 1)[1].split()[0]
    out = tmp_path / "policy.json"
    assert main(["policy", "export", "--session", sid, "--db", url, "--out", str(out)]) == 0
    data = json.loads(out.read_text())
    assert data["actions"] == {"n": 1, "names": ["torque"], "kind": "box", "low": [-2.0],
                               "high": [2.0], "sd": [0.4]}
    assert data["policy"].startswith("gaussian")
    policy = tpq_policy.load(out)
    a = policy.act(np.array([1.0, 0.0, 0.0]), np.random.default_rng(0))
    assert a.dtype == np.float64 and a.shape == (1,) and -2.0 <= a[0] <= 2.0
    with pytest.raises(ValueError, match="not action probabilities"):
        policy.probs(np.array([1.0, 0.0, 0.0]))
    d = get_domain(PENDULUM)
    gym_returns = tpq_policy.gymnasium_returns(policy, 10, 3)
    tpq_returns = [episode_returns(d, policy.theta, 1, np.random.default_rng([3, i]))[0, 0]
                   for i in range(10)]
    assert gym_returns == tpq_returns
    assert len(set(gym_returns)) > 3


def test_a_person_teaches_pendulum_through_the_api(tmp_path):
    """A human session on Pendulum-v1: its queries carry each run's (K, 1) torques, an answer
    is taken, and ``GET /policy`` names the Gaussian family of the (1, F) MAP."""
    with client(tmp_path) as c:
        sid, h, _ = new_session(c, domain=PENDULUM, selector="ebc", settings=TINY)
        q = current_query(c, sid, h)
        runs = q["trajectories"]
        assert np.shape(runs[0]["actions"]) == (50, 1) and np.shape(runs[0]["states"]) == (51, 8)
        assert answer(c, sid, h, q["id"], "A").status_code == 200
        q2 = poll(c, f"/api/v1/sessions/{sid}/query", h,
                  lambda r: r.status_code == 200 and r.json()["id"] != q["id"])
        assert q2.status_code == 200
        got = poll(c, f"/api/v1/sessions/{sid}/policy", h, lambda r: r.status_code != 202)
        assert got.status_code == 200, got.text
        body = got.json()
        assert body["policy"] == "gaussian" and np.shape(body["theta"]) == (1, 4)
        assert body["action_names"] == ["torque"]


class _Acting(gym.Env):
    """An environment acting in whatever space it is registered with."""

    metadata = {"render_modes": []}

    def __init__(self, space, render_mode=None) -> None:
        self.action_space = space
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


@pytest.mark.parametrize("env_id, space, says", [
    ("MultiAct-v0", gym.spaces.MultiDiscrete([2, 3]), "MultiDiscrete action space"),
    ("FreeAct-v0", gym.spaces.Box(-np.inf, np.inf, (1,)), "unbounded"),
    ("PlaneAct-v0", gym.spaces.Box(-1.0, 1.0, (2, 2)), "a Box of one axis"),
])
def test_action_spaces_tpq_cannot_use_are_refused_by_name(env_id, space, says):
    from core.domains.gym_adapter import GymnasiumDomain

    if env_id not in gym.registry:
        gym.register(env_id, entry_point=_Acting, kwargs={"space": space})
    with pytest.raises(ValueError, match=says):
        GymnasiumDomain(env_id)


def test_a_pendulum_run_replays_as_the_environments_own_frames(pendulum):
    d = pendulum
    rng = np.random.default_rng(7)
    run = rollout(d, d.target_theta, d.sample_query_start(1, rng), 1, 12, rng).states[0, 0, 0]
    frames = d.render_frames(run)
    assert frames.shape == (13, 250, 250, 3) and frames.dtype == np.uint8
    assert not np.array_equal(frames[0], frames[-1])  # the pendulum moved


@pytest.mark.slow
def test_an_onnx_export_of_a_box_policy_gives_the_loaders_clipped_mean(pendulum, tmp_path, capsys):
    ort = pytest.importorskip("onnxruntime")
    from app.sessions.policy_file import _actions, _domain

    d = pendulum
    info, features, _ = _domain(PENDULUM)
    theta = d.target_theta
    path, model = tmp_path / "p.json", tmp_path / "p.onnx"
    path.write_text(json.dumps({"format": "tpq-policy", "version": 1, "domain": info,
                                "features": features, "theta": {"map": theta.tolist()},
                                "actions": _actions(d)}))
    assert main(["policy", "onnx", str(path), "--out", str(model)]) == 0
    assert "action (clipped mean) and mean" in capsys.readouterr().out
    policy = tpq_policy.load(path)
    obs = d.sample_query_start(200, np.random.default_rng(8))[:, : d.n_obs]
    run = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"])
    action, mean = run.run(["action", "mean"], {"obs": np.ascontiguousarray(obs)})
    np.testing.assert_allclose(mean, policy.mean(obs), rtol=0, atol=1e-12)
    np.testing.assert_allclose(action, np.clip(policy.mean(obs), -2.0, 2.0), rtol=0, atol=1e-12)
    assert np.any(np.abs(mean) > 2.0)  # some means are clipped
    np.testing.assert_allclose(policy.greedy(obs[0]), action[0], rtol=0, atol=1e-12)

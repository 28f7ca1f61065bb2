"""N-D Box observations through the Gymnasium adapter: flattened (``tests/gym_reach2d.py``, a
``(2, 2)`` observation registered here), taught end to end, its policy file run by the loader;
images, Dict and Tuple spaces refused by name."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("gymnasium")
import gymnasium  # noqa: E402

import tpq_policy  # noqa: E402
from app import domains as app_domains  # noqa: E402
from app.domains import check_domain, domain_names, get_domain  # noqa: E402
from app.sessions.policy_file import _domain  # noqa: E402
from core.domains.gym_adapter import GymnasiumDomain  # noqa: E402
from core.policy import probs  # noqa: E402
from core.rollout import episode_returns  # noqa: E402
from tests import gym_reach2d  # noqa: E402
from tests.learning_support import normalised_map_returns  # noqa: E402

NAME = "gymnasium:" + gym_reach2d.ENV_ID


class _Spaces(gymnasium.Env):
    """An environment observing whatever space it is registered with."""

    metadata = {"render_modes": []}

    def __init__(self, space: gymnasium.Space, render_mode: str | None = None) -> None:
        self.observation_space, self.action_space = space, gymnasium.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.observation_space.sample(), {}

    def step(self, action):
        return self.observation_space.sample(), 0.0, False, False, {}


BOX = gymnasium.spaces.Box(-1.0, 1.0, (3,), np.float32)
REFUSED = {
    "RGBImage-v0": (gymnasium.spaces.Box(0, 255, (8, 6, 3), np.uint8), "an image"),
    "GreyImage-v0": (gymnasium.spaces.Box(0, 255, (8, 6), np.uint8), "an image"),
    "DictObs-v0": (gymnasium.spaces.Dict({"a": BOX, "b": BOX}), "a Dict space"),
    "TupleObs-v0": (gymnasium.spaces.Tuple((BOX, BOX)), "a Tuple space"),
    "DiscreteObs-v0": (gymnasium.spaces.Discrete(4), "a Discrete space"),
}


@pytest.fixture
def targets(monkeypatch, tmp_path):
    """Reach2D-v0 and Reach2DSeeded-v0 registered, their target in a targets folder of our own."""
    gym_reach2d.register()
    for env_id in (gym_reach2d.ENV_ID, gym_reach2d.SEEDED_ID):
        (tmp_path / f"{env_id}.json").write_text(
            json.dumps({"weights": gym_reach2d.target_weights().tolist()}))
    monkeypatch.setenv("TPQ_GYMNASIUM_TARGETS", str(tmp_path))
    app_domains._gymnasium.cache_clear()
    yield
    app_domains._gymnasium.cache_clear()


@pytest.fixture
def reach2d(targets):
    return get_domain(NAME)


def test_a_2d_observation_is_flattened_in_c_order(reach2d):
    d = reach2d
    assert d.obs_shape == (2, 2) and d.n_obs == 4 and d.start_mode == "state"
    assert d.state_names[:4] == ("obs_0", "obs_1", "obs_2", "obs_3")
    assert d.theta_shape == (5, 5) and NAME in domain_names()
    s = d.sample_start(3, np.random.default_rng(0))
    env = gymnasium.make(gym_reach2d.ENV_ID).unwrapped
    seeds = np.random.default_rng(0).integers(0, 2**31, 3)
    for row, seed in zip(s, seeds, strict=True):
        obs, _ = env.reset(seed=int(seed))
        np.testing.assert_array_equal(row[:4], obs.reshape(-1))  # p_x, p_y, g_x, g_y
    np.testing.assert_allclose(d.features(s), np.c_[np.ones(3), s[:, :4] / d.obs_scale])
    # the reward basis: the flattened scaled observation reached, a bias, the action
    nxt = d.step(s, np.array([2, 0, 4]), np.random.default_rng(0))
    psi = d.reward_basis(s, np.array([2, 0, 4]), nxt)
    assert d.reward_basis_names[:5] == ("obs_0", "obs_1", "obs_2", "obs_3", "bias")
    np.testing.assert_allclose(psi[:, :4], nxt[:, :4] / d.obs_scale)
    np.testing.assert_array_equal(psi[:, 4:], np.c_[np.ones(3), np.eye(5)[[2, 0, 4]]])
    np.testing.assert_allclose(nxt[0, 0], s[0, 0] + 0.1, atol=1e-6)  # "right" moved p_x
    # target weights on [1, obs] in the environment's units, scaled per flattened entry
    np.testing.assert_allclose(d.target_theta, gym_reach2d.target_weights()
                               * np.r_[1.0, d.obs_scale])
    fm = d.feature_map()
    assert fm["observation_shape"] == [2, 2] and len(fm["variables"]) == 4


def test_a_module_prefixed_id_imports_the_module_that_registers_it(monkeypatch):
    """Gymnasium's ``module:EnvId`` (as ``gym.make`` takes it): highway-env's environments
    register themselves on ``import highway_env``, so ``gymnasium:highway_env:highway-v0``."""
    monkeypatch.delitem(gymnasium.registry, gym_reach2d.ENV_ID, raising=False)
    monkeypatch.delitem(__import__("sys").modules, "tests.gym_reach2d")
    app_domains._gymnasium.cache_clear()
    try:
        d = get_domain("gymnasium:tests.gym_reach2d:" + gym_reach2d.ENV_ID)
        assert d.obs_shape == (2, 2) and d.env_id == "tests.gym_reach2d:Reach2D-v0"
        assert d.sample_start(2, np.random.default_rng(0)).shape == (2, d.state_dim)
    finally:
        app_domains._gymnasium.cache_clear()


@pytest.mark.parametrize("env_id", sorted(REFUSED))
def test_images_dicts_tuples_and_other_spaces_are_refused_by_name(env_id):
    space, why = REFUSED[env_id]
    if env_id not in gymnasium.registry:
        gymnasium.register(env_id, entry_point=_Spaces, kwargs={"space": space})
    with pytest.raises(ValueError) as err:
        GymnasiumDomain(env_id)
    msg = str(err.value)
    assert f"{env_id} observes {space}" in msg and why in msg, msg
    with pytest.raises(ValueError, match="observes"):
        check_domain("gymnasium:" + env_id)


def test_a_1d_uint8_box_is_not_an_image():
    """A vector of bytes (an Atari RAM observation) is a vector, not a picture."""
    env_id = "ByteVector-v0"
    if env_id not in gymnasium.registry:
        gymnasium.register(env_id, entry_point=_Spaces,
                           kwargs={"space": gymnasium.spaces.Box(0, 255, (6,), np.uint8)})
    d = GymnasiumDomain(env_id)
    assert d.obs_shape == (6,) and "observation_shape" not in d.feature_map()


def test_the_loaders_probabilities_are_cores_for_a_2d_observation(reach2d):
    """The file's features (the flattened map) against core's: one ``(2, 2)`` observation as
    Gymnasium gives it, and a batch ``(n, 2, 2)``; a wrong shape is named."""
    d = reach2d
    rng = np.random.default_rng(5)
    theta = rng.normal(size=d.theta_shape) * 3.0
    info, features, _ = _domain(NAME)
    data = {"format": "tpq-policy", "version": 1, "domain": info, "features": features,
            "theta": {"map": theta.tolist()},
            "actions": {"n": d.n_actions, "names": list(d.action_names)}}
    policy = tpq_policy.from_dict(json.loads(json.dumps(data)))
    rows = d.sample_query_start(300, rng)
    obs = rows[:, :4].reshape(300, 2, 2)  # as the environment returns them
    want = probs(d.features(rows), theta)
    np.testing.assert_allclose(policy.probs(obs), want, rtol=0, atol=1e-12)
    np.testing.assert_allclose(policy.probs(obs[0]), want[0], rtol=0, atol=1e-12)
    assert policy.probs(obs).min() < 0.05
    with pytest.raises(ValueError, match=r"must have shape \(2, 2\)"):
        policy.probs(rows[:, :4])
    try:  # the ONNX export takes the flattened observation (n, O)
        import onnxruntime

        from app.policy_onnx import onnx_model
    except ModuleNotFoundError:
        pass
    else:
        run = onnxruntime.InferenceSession(onnx_model(data))
        assert run.get_inputs()[0].shape == ["n", 4]
        got = run.run(None, {run.get_inputs()[0].name: rows[:, :4]})[0]
        np.testing.assert_allclose(got, want, rtol=0, atol=1e-12)
    # the file's returns in Gymnasium itself, episode for episode tpq's evaluation's
    gym = tpq_policy.gymnasium_returns(policy, 10, 3)
    tpq = [episode_returns(d, theta, 1, np.random.default_rng([3, i]))[0, 0] for i in range(10)]
    np.testing.assert_allclose(gym, tpq, rtol=1e-5)


@pytest.mark.slow
def test_the_automated_expert_teaches_a_2d_observation_from_seeded_starts(targets):
    """An automated-expert session (core.protocol.automated_session, as ``tpq run``) on
    Reach2DSeeded-v0: a 2-D observation, and starts rebuilt from ``reset`` seeds and warm-up
    steps (the ``"seed"`` start mode, LunarLander's). Random queries of 10 steps, HMC on the
    surrogate with 8 chains: the MAP's normalised return rises from below uniform random's to
    well above it by 10 queries. Measured: −0.43 at 0, 0.48 at 10 (seed 0; seeds 1 and 2: 0.38
    and 0.26 at 10). LunarLander's own learning is an experiment (docs/results.md, "Gymnasium
    tasks"), 400–500 s a run."""
    name = "gymnasium:" + gym_reach2d.SEEDED_ID
    d = get_domain(name)
    assert d.start_mode == "seed" and d.stateful and d.obs_shape == (2, 2)
    before, after = normalised_map_returns(name, "random", 10, 0, (0, 10), segment_length=10,
                                           n_chains=8)
    assert after >= 0.3 and after > before + 0.5, (before, after)

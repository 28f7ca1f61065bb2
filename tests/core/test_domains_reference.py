"""The closed-form domains against Gymnasium's own implementations, plus their shared contracts.

Each reference test starts a batch of Gymnasium environments in the same states as our batch
(by setting the environment's internal state), feeds both the same random action sequence and
compares the whole trajectory, 100 steps long, to 1e-9.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from gymnasium.envs.classic_control.acrobot import AcrobotEnv
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from gymnasium.envs.classic_control.mountain_car import MountainCarEnv

from core.domains import Domain, builtin_domain
from core.domains.acrobot import Acrobot
from core.domains.cart_pole import CartPole
from core.domains.mountain_car import MountainCar
from core.rollout import episode_returns, rollout

CLOSED_FORM = ("mountain_car", "cart_pole", "acrobot")
STEPS = 100
N_STARTS = 6


def run_both(
    domain: Domain,
    envs: list[Any],
    starts: np.ndarray,
    actions: np.ndarray,
    gym_action: Callable[[int], int],
    read_state: Callable[[Any], Any],
    before_step: Callable[[Any, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Step our batch and one Gymnasium env per row; return both ``(STEPS, n, S)`` histories
    and Gymnasium's ``terminated`` flags ``(STEPS, n)``."""
    rng = np.random.default_rng(0)  # the closed-form domains are deterministic
    ours, ref, done = [], [], []
    s = starts.copy()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # Gymnasium warns about stepping past termination
        for t in range(STEPS):
            s = domain.step(s, actions[t], rng)
            ours.append(s)
            row_s, row_d = [], []
            for env, a in zip(envs, actions[t], strict=True):
                if before_step is not None:
                    before_step(env, int(a))
                _, _, terminated, _, _ = env.step(gym_action(int(a)))
                row_s.append(read_state(env))
                row_d.append(terminated)
            ref.append(row_s)
            done.append(row_d)
    return np.array(ours), np.array(ref, dtype=np.float64), np.array(done)


def test_mountain_car_matches_gymnasium() -> None:
    d = MountainCar()
    rng = np.random.default_rng(1)
    starts = d.sample_query_start(N_STARTS, rng)
    actions = rng.integers(0, 2, (STEPS, N_STARTS))
    envs = []
    for s in starts:
        env = MountainCarEnv()
        env.reset(seed=0)
        env.state = (float(s[0]), float(s[1]))
        envs.append(env)
    ours, ref, _ = run_both(d, envs, starts, actions,
                            gym_action=lambda a: 2 * a,  # ours push ±1 = Gymnasium's 0 and 2
                            read_state=lambda env: [float(v) for v in env.state])
    assert ours.shape == ref.shape == (STEPS, N_STARTS, 2)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    # the trajectories must actually go somewhere for the comparison to mean anything
    assert np.ptp(ours[:, :, 0], axis=0).min() > 0.05


def _cart_pole_envs(starts: np.ndarray) -> list[CartPoleEnv]:
    envs = []
    for s in starts:
        env = CartPoleEnv()
        env.reset(seed=0)
        env.state = s.copy()
        envs.append(env)
    return envs


def test_cart_pole_matches_gymnasium_with_its_two_forces() -> None:
    d = CartPole()
    rng = np.random.default_rng(2)
    starts = d.sample_query_start(N_STARTS, rng)
    actions = 2 * rng.integers(0, 2, (STEPS, N_STARTS))  # ours 0 = -10 N, 2 = +10 N
    ours, ref, done = run_both(d, _cart_pole_envs(starts), starts, actions,
                               gym_action=lambda a: a // 2,
                               read_state=lambda env: env.state)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(d.terminal(ours.reshape(-1, 4)), done.reshape(-1))
    assert done.any() and not done.all()  # both sides of the failure test were exercised


def test_cart_pole_zero_force_matches_gymnasium_with_force_mag_zero() -> None:
    """Our third action, F = 0, is Gymnasium's equations with its force magnitude set to 0."""
    d = CartPole()
    rng = np.random.default_rng(3)
    starts = d.sample_query_start(N_STARTS, rng)
    actions = rng.integers(0, 3, (STEPS, N_STARTS))

    def set_force(env: CartPoleEnv, a: int) -> None:
        env.force_mag = abs(float(d.forces[a]))

    ours, ref, _ = run_both(d, _cart_pole_envs(starts), starts, actions,
                            gym_action=lambda a: int(a == 2),
                            read_state=lambda env: env.state, before_step=set_force)
    assert (actions == 1).mean() > 0.2
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)


def test_acrobot_matches_gymnasium_book_dynamics() -> None:
    d = Acrobot()
    rng = np.random.default_rng(4)
    starts = d.sample_query_start(N_STARTS, rng)
    actions = rng.integers(0, 3, (STEPS, N_STARTS))
    envs = []
    for s in starts:
        env = AcrobotEnv()
        env.reset(seed=0)
        env.book_or_nips = "book"
        env.torque_noise_max = 0.0
        env.state = s.copy()
        envs.append(env)
    ours, ref, done = run_both(d, envs, starts, actions, gym_action=lambda a: a,
                               read_state=lambda env: env.state)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-9)
    # Gymnasium ends its swing-up task when the foot rises above height 1: our foot agrees
    foot_y = d.foot(ours.reshape(-1, 4))[:, 1]
    np.testing.assert_array_equal(foot_y > 1.0, done.reshape(-1))
    assert done.any()
    # wrapping and clipping were exercised and respected
    assert np.abs(ours[..., :2]).max() <= np.pi
    assert np.abs(ours[..., 2]).max() <= 4 * np.pi and np.abs(ours[..., 3]).max() <= 9 * np.pi


def test_acrobot_compiled_step_and_basis_are_the_numpy_formulation_bit_for_bit() -> None:
    """The compiled step and reward basis (core/domains/_acrobot_kernels.py) against their NumPy
    formulation, ``Acrobot.step_numpy`` and ``reward_basis_numpy``, with ``assert_array_equal``:
    every Acrobot result measured with the NumPy step reproduces. States beyond P̂0's box (up to
    3× its half-widths) exercise the wrap by one and more turns and both speed clips."""
    d = Acrobot()
    rng = np.random.default_rng(11)
    n = 4000
    s = d.sample_query_start(n, rng) * rng.uniform(0.2, 3.0, (n, 4))
    clipped = np.zeros(2, dtype=bool)
    for _ in range(30):
        a = rng.integers(0, 3, n)
        got, want = d.step(s, a, rng), d.step_numpy(s, a)
        np.testing.assert_array_equal(got, want)
        np.testing.assert_array_equal(d.reward_basis(s, a, got), d.reward_basis_numpy(s, a, got))
        clipped |= (np.abs(got[:, 2:]) == [d.max_vel_1, d.max_vel_2]).any(axis=0)
        s = got
    assert clipped.all()
    # a batch of one and a non-contiguous batch (every other row) step as their rows do
    np.testing.assert_array_equal(d.step(s[::2], a[::2], rng), d.step_numpy(s[::2], a[::2]))
    np.testing.assert_array_equal(d.step(s[:1], a[:1], rng), d.step_numpy(s[:1], a[:1]))


# ---- closed forms ------------------------------------------------------------------------------
def test_cart_pole_reward_and_failure_closed_form() -> None:
    d = CartPole()
    s = np.array([[0.0, 0.3, 0.0, -0.2],  # upright at the centre
                  [1.2, 0.0, d.theta_threshold / 2, 0.0],  # half-way on both
                  [2.5, 0.0, 0.3, 0.0]])  # beyond both bounds
    np.testing.assert_allclose(d.reward(s, s), [0.0, -0.5, -2.0])
    np.testing.assert_array_equal(d.terminal(s), [False, False, True])
    np.testing.assert_array_equal(d.terminal_reward(s), [-2.0, -2.0, -2.0])
    assert d.theta_threshold == pytest.approx(0.20944, abs=1e-5)
    # the target's logits are (−βu, 0, βu), u = 0.5x + 1.0ẋ + 10θ + 1.5θ̇, on scaled features
    u = s @ np.array([0.5, 1.0, 10.0, 1.5])
    np.testing.assert_allclose(d.features(s) @ d.target_theta.T,
                               np.stack([-3.0 * u, 0 * u, 3.0 * u], axis=1), atol=1e-12)


def test_acrobot_reward_closed_form() -> None:
    d = Acrobot()
    s = np.array([[0.0, 0.0, 0.0, 0.0],  # hanging down: foot at (0, -2)
                  [np.pi, 0.0, 0.0, 0.0],  # handstand: foot at (0, 2)
                  [np.pi / 2, 0.0, 0.0, 0.0]])  # both links horizontal: foot at (2, 0)
    np.testing.assert_allclose(d.foot(s), [[0, -2], [0, 2], [2, 0]], atol=1e-12)
    np.testing.assert_allclose(d.reward(s, s), [-4.0, 0.0, -np.sqrt(8.0)], atol=1e-12)
    assert not d.terminal(s).any()


def test_cart_pole_target_balances() -> None:
    d = CartPole()
    r = episode_returns(d, d.target_theta, 100, np.random.default_rng(5))
    # one failure would cost at least -2 for each remaining step; balanced it stays near 0
    assert r.min() > -20.0


# ---- contracts shared by every closed-form domain ---------------------------------------------
@pytest.mark.parametrize("name", CLOSED_FORM)
@pytest.mark.parametrize("n", [1, 7])
def test_shapes_and_dtypes(name: str, n: int) -> None:
    d = builtin_domain(name)
    rng = np.random.default_rng(6)
    S, A, F = d.state_dim, d.n_actions, d.n_features
    assert d.action_values.shape[0] == A and d.action_values.ndim == 2
    assert d.state_scale.shape == (S,) and (d.state_scale > 0).all()
    assert d.target_theta.shape == d.theta_shape == (A, F)
    for s in (d.sample_start(n, rng), d.sample_query_start(n, rng)):
        assert s.shape == (n, S) and s.dtype == np.float64
        a = rng.integers(0, A, n)
        s2 = d.step(s, a, rng)
        assert s2.shape == (n, S) and s2.dtype == np.float64
        assert d.features(s).shape == (n, F)
        assert d.terminal(s).shape == (n,) and d.terminal(s).dtype == bool
        assert d.reward(s, s2).shape == (n,)
        assert d.terminal_reward(s).shape == (n,)
        # a single system is a batch of one: each row steps as it does alone
        rows = np.concatenate([d.step(s[i:i + 1], a[i:i + 1], rng) for i in range(n)])
        np.testing.assert_array_equal(rows, s2)


@pytest.mark.parametrize("name", CLOSED_FORM)
def test_query_starts_are_live(name: str) -> None:
    d = builtin_domain(name)
    assert not d.terminal(d.sample_query_start(2000, np.random.default_rng(7))).any()


@pytest.mark.parametrize("name", ["cart_pole", "acrobot"])
def test_query_starts_lie_within_the_state_scale(name: str) -> None:
    """For these two the scale is the half-width of P̂0's box (or the failure bound)."""
    d = builtin_domain(name)
    s = d.sample_query_start(2000, np.random.default_rng(7))
    assert (np.abs(s) <= d.state_scale).all()
    assert (np.abs(s).max(axis=0) > 0.5 * d.state_scale).all()


@pytest.mark.parametrize("name", CLOSED_FORM)
def test_deterministic_for_a_fixed_seed(name: str) -> None:
    d = builtin_domain(name)
    thetas = np.stack([d.target_theta, np.zeros(d.theta_shape)])

    def run(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        rng = np.random.default_rng(seed)
        ro = rollout(d, thetas, d.sample_query_start(4, rng), 3, d.K, rng)
        return ro.states, ro.actions, episode_returns(d, thetas, 3, rng, horizon=40)

    a, b, c = run(8), run(8), run(9)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


# (domain, episodes, the least gap between target and uniform mean returns over T steps).
# Measured with this seed (target / uniform): Mountain Car -151 / -500, Cart-Pole -5.4 / -959,
# Acrobot -1165 / -1884 (mean foot distance 2.33 / 3.77).
MARGINS = [("mountain_car", 20, 250.0), ("cart_pole", 20, 500.0), ("acrobot", 20, 400.0)]


@pytest.mark.parametrize(("name", "episodes", "gap"), MARGINS)
def test_target_beats_uniform_random(name: str, episodes: int, gap: float) -> None:
    d = builtin_domain(name)
    thetas = np.stack([d.target_theta, np.zeros(d.theta_shape)])
    r = episode_returns(d, thetas, episodes, np.random.default_rng(10)).mean(axis=1)
    assert r[0] - r[1] > gap, f"{name}: target {r[0]:.1f}, uniform {r[1]:.1f}"

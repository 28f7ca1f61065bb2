"""Bicycle balancing against hand-computed Randløv & Alstrøm equations and measured behaviour."""

from __future__ import annotations

import math

import numpy as np
import pytest

from core.domains import builtin_domain
from core.domains.bicycle import Bicycle
from core.policy import logits
from core.rollout import episode_returns, rollout

BIG = 9999999.0


@pytest.fixture
def bike() -> Bicycle:
    return Bicycle()


def hand_step(s: tuple[float, ...], torque: float, disp: float, w: float) -> list[float]:
    """One step written out with the paper's constants typed in, scalar by scalar."""
    omega, omega_d, theta, theta_d, psi = s
    dt, v, g, h, l, c, R = 0.01, 10 / 3.6, 9.82, 0.94, 1.11, 0.66, 0.34  # noqa: E741
    Mc, Md, Mp = 15.0, 1.7, 60.0
    M = Mc + Mp
    sigma_dot = v / R
    I_bike = 13 / 3 * Mc * h**2 + Mp * (h + 0.3) ** 2
    I_dc, I_dv, I_dl = Md * R**2, 1.5 * Md * R**2, 0.5 * Md * R**2
    if theta != 0:
        r_cm = math.sqrt((l - c) ** 2 + l**2 / math.tan(theta) ** 2)
        r_f = l / abs(math.sin(theta))
        r_b = l / abs(math.tan(theta))
    else:
        r_cm = r_f = r_b = BIG
    sgn = math.copysign(1.0, theta) if theta != 0 else 0.0
    phi = omega + math.atan((disp + w) / h)
    omega_dd = (h * M * g * math.sin(phi) - math.cos(phi) * (
        I_dc * sigma_dot * theta_d + sgn * v**2 * (Md * R * (1 / r_f + 1 / r_b) + M * h / r_cm))) / I_bike
    theta_dd = (torque - I_dv * sigma_dot * omega_d) / I_dl
    omega_d += dt * omega_dd
    omega += dt * omega_d
    theta_d += dt * theta_dd
    theta = max(-1.3963, min(1.3963, theta + dt * theta_d))
    psi += dt * sgn * v / r_b
    return [omega, omega_d, theta, theta_d, psi]


def numpy_step(bike: Bicycle, s: np.ndarray, a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The step as NumPy array passes, the reference the compiled kernel matches bit for bit:
    the same operations in the same order."""
    omega, omega_d, theta, theta_d, psi = s.T
    torque, disp = bike.action_values[a, 0], bike.action_values[a, 1]
    l = bike.wheelbase  # noqa: E741
    straight = theta == 0.0
    safe = np.where(straight, 1.0, theta)
    tan = np.tan(safe)
    r_cm = np.where(straight, BIG, np.sqrt((l - bike.c) ** 2 + l**2 / tan**2))
    r_f = np.where(straight, BIG, l / np.abs(np.sin(safe)))
    r_b = np.where(straight, BIG, l / np.abs(tan))
    v, sign = bike.speed, np.sign(theta)
    phi = omega + np.arctan((disp + w) / bike.h)
    omega_dd = (bike.h * bike.mass * bike.gravity * np.sin(phi) - np.cos(phi) * (
        bike.inertia_dc * bike.sigma_dot * theta_d + sign * v**2 * (
            bike.mass_tyre * bike.tyre_radius * (1.0 / r_f + 1.0 / r_b)
            + bike.mass * bike.h / r_cm))) / bike.inertia_bike
    theta_dd = (torque - bike.inertia_dv * bike.sigma_dot * omega_d) / bike.inertia_dl
    omega_d = omega_d + bike.dt * omega_dd
    theta_d = theta_d + bike.dt * theta_dd
    psi = (psi + bike.dt * sign * v / r_b + np.pi) % (2 * np.pi) - np.pi
    return np.stack([omega + bike.dt * omega_d, omega_d,
                     np.clip(theta + bike.dt * theta_d, -bike.max_handlebar, bike.max_handlebar),
                     theta_d, psi], axis=1)


def test_compiled_step_and_features_are_the_numpy_formulation_bit_for_bit(bike: Bicycle) -> None:
    rng = np.random.default_rng(11)
    n = 5000
    s = np.concatenate([rng.uniform(-1, 1, (n, 4)) * [0.3, 3.0, 1.4, 30.0],
                        rng.uniform(-np.pi, np.pi, (n, 1))], axis=1)
    s[::5, 2] = 0.0  # straight ahead
    s[1::7, 4] = np.pi - 1e-4  # about to wrap past +π
    s[2::7, 4] = -np.pi + 1e-5  # and past −π
    s[3::9, 2:4] = (1.39, 60.0)  # the handlebar driven into its stop
    a = rng.integers(0, 5, n)
    got = bike.step(s, a, np.random.default_rng(12))
    want = numpy_step(bike, s, a, np.random.default_rng(12).uniform(-0.02, 0.02, n))
    np.testing.assert_array_equal(got, want)
    assert np.any(got[:, 2] == 1.3963) and np.any(np.abs(got[:, 4] - s[:, 4]) > 6)  # both seen
    w, wd, t, td, psi = s.T
    ph = np.where(psi > 0, -np.pi - psi, np.pi - psi)
    want_phi = np.stack([np.ones(n), w, wd, w * w, wd * wd, w * wd, t, td, t * t, td * td, t * td,
                         w * t, w * t * t, w * t * w, psi, psi * psi, psi * t, ph, ph * ph, ph * t],
                        axis=1)
    np.testing.assert_array_equal(bike.features(s), want_phi)


# ---- equations -------------------------------------------------------------------------------
def test_derived_constants(bike: Bicycle) -> None:
    # 13/3·15·0.94² + 60·1.24² = 57.434 + 92.256
    assert bike.inertia_bike == pytest.approx(149.69)
    assert bike.inertia_dc == pytest.approx(0.19652)
    assert bike.inertia_dv == pytest.approx(0.29478)
    assert bike.inertia_dl == pytest.approx(0.09826)
    assert bike.sigma_dot == pytest.approx(8.16993, rel=1e-5)
    assert bike.mass == 75.0


def test_radius_formulas(bike: Bicycle) -> None:
    r_cm, r_f, r_b = bike.radii(np.array([0.3, -0.3, 0.0]))
    # tan 0.3 = 0.309336, sin 0.3 = 0.295520
    assert r_b[0] == pytest.approx(1.11 / 0.309336, rel=1e-6)
    assert r_f[0] == pytest.approx(1.11 / 0.295520, rel=1e-6)
    assert r_cm[0] == pytest.approx(math.sqrt(0.45**2 + (1.11 / 0.309336) ** 2), rel=1e-6)
    for r in (r_cm, r_f, r_b):
        assert r[1] == r[0]  # the radii do not depend on the side of the turn
        assert r[2] == BIG


def test_one_step_matches_hand_computation() -> None:
    bike = Bicycle(noise=0.0)
    s = (0.05, -0.2, 0.3, 0.4, 1.0)
    for a, (torque, disp) in enumerate(bike.action_values):
        got = bike.step(np.array([s]), np.array([a]), np.random.default_rng(0))[0]
        np.testing.assert_allclose(got, hand_step(s, torque, disp, 0.0), rtol=1e-12, atol=1e-15)
    # leaning right (d = +0.02) tips the bike to the right faster than no action does
    lean = bike.step(np.array([s]), np.array([3]), np.random.default_rng(0))[0]
    none = bike.step(np.array([s]), np.array([4]), np.random.default_rng(0))[0]
    assert lean[1] > none[1]


def test_noise_is_the_riders_displacement_from_the_rng(bike: Bicycle) -> None:
    s = np.array([[0.05, -0.2, -0.3, 0.4, -2.0], [0.01, 0.1, 0.2, -0.1, 3.0]])
    a = np.array([0, 2])
    got = bike.step(s, a, np.random.default_rng(7))
    w = np.random.default_rng(7).uniform(-0.02, 0.02, 2)
    for i in range(2):
        np.testing.assert_allclose(got[i], hand_step(tuple(s[i]), *bike.action_values[a[i]], w[i]),
                                   rtol=1e-12, atol=1e-15)


def test_straight_handlebar_branch() -> None:
    bike = Bicycle(noise=0.0)
    s = np.array([[0.02, 0.1, 0.0, 0.0, 0.5]])
    got = bike.step(s, np.array([4]), np.random.default_rng(0))[0]
    # sign(0) = 0 removes the turning terms: only gravity acts on the tilt
    omega_dd = 0.94 * 75 * 9.82 * math.sin(0.02) / 149.69
    assert got[1] == pytest.approx(0.1 + 0.01 * omega_dd, rel=1e-12)
    assert got[0] == pytest.approx(0.02 + 0.01 * got[1], rel=1e-12)
    assert got[4] == 0.5  # heading unchanged when riding straight
    # the gyroscopic term brakes the bars against the tilt rate
    assert got[3] == pytest.approx(-0.01 * 0.29478 * (10 / 3.6 / 0.34) * 0.1 / 0.09826, rel=1e-6)


def test_handlebar_is_clipped(bike: Bicycle) -> None:
    s = np.array([[0.0, 0.0, 1.39, 50.0, 0.0], [0.0, 0.0, -1.39, -50.0, 0.0]])
    got = bike.step(s, np.array([1, 0]), np.random.default_rng(0))
    np.testing.assert_array_equal(got[:, 2], [1.3963, -1.3963])


def test_heading_turns_with_the_handlebar_and_wraps(bike: Bicycle) -> None:
    rng = np.random.default_rng(0)
    s = np.array([[0.0, 0.0, 0.3, 0.0, 0.0], [0.0, 0.0, -0.3, 0.0, 0.0],
                  [0.0, 0.0, 0.3, 0.0, math.pi - 1e-4]])
    got = bike.step(s, np.array([4, 4, 4]), rng)
    turn = 0.01 * (10 / 3.6) * 0.309336 / 1.11  # dt · v / r_b
    assert got[0, 4] == pytest.approx(turn, rel=1e-5)
    assert got[1, 4] == pytest.approx(-turn, rel=1e-5)
    assert got[2, 4] == pytest.approx(-math.pi + turn - 1e-4, rel=1e-5)


def test_fall_is_terminal_and_penalised(bike: Bicycle) -> None:
    limit = math.pi / 15
    s = np.array([[limit - 1e-9, 0, 0, 0, 0], [-limit - 1e-9, 0, 0, 0, 0], [0.1, 0, 0, 0, 0]])
    np.testing.assert_array_equal(bike.terminal(s), [False, True, False])
    r = bike.reward(np.zeros((3, 5)), s)
    assert r[0] == pytest.approx(-1.0)
    assert r[1] == pytest.approx(-1.0 - 1000.0)
    assert r[2] == pytest.approx(-0.1 / limit)
    # the fall costs more than any K-step run of the per-step penalty
    assert 1000.0 > bike.K * 1.0
    # a fallen step earns the worst a live one can, so staying up longer always pays
    np.testing.assert_array_equal(bike.terminal_reward(s), -1.0)


def test_episode_return_counts_every_step_after_the_fall(bike: Bicycle) -> None:
    # uniform random falls within 300 steps; over a 600-step horizon each episode's return is
    # its live steps' rewards (the fall's −1000 included) plus −1 for every step spent fallen
    H, n = 600, 12
    got = episode_returns(bike, np.zeros(bike.theta_shape), n, np.random.default_rng(9),
                          horizon=H)[0]
    upright = np.zeros((n, 5))  # P0, which episode_returns draws without using the generator
    runs = rollout(bike, np.zeros(bike.theta_shape), upright, 1, H, np.random.default_rng(9))
    s, alive = runs.states[0, :, 0], runs.alive[0, :, 0]  # (n, H+1, 5), (n, H)
    lived = alive.sum(-1)
    assert lived.max() < H
    want = [bike.reward(s[i, :k], s[i, 1:k + 1]).sum() - (H - k) for i, k in enumerate(lived)]
    np.testing.assert_allclose(got, want, rtol=1e-12)
    assert np.all(got < -1000.0 - (H - 300))


def test_features(bike: Bicycle) -> None:
    s = np.array([[0.1, 0.2, 0.3, 0.4, 1.0], [0.1, 0.2, 0.3, 0.4, -1.0]])
    phi = bike.features(s)
    w, wd, t, td = 0.1, 0.2, 0.3, 0.4
    base = [1, w, wd, w * w, wd * wd, w * wd, t, td, t * t, td * td, t * td, w * t, w * t * t, w * w * t]
    ph = -math.pi - 1.0  # ψ > 0
    np.testing.assert_allclose(phi[0], base + [1.0, 1.0, t, ph, ph * ph, ph * t])
    ph = math.pi + 1.0  # ψ ≤ 0
    np.testing.assert_allclose(phi[1], base + [-1.0, 1.0, -t, ph, ph * ph, ph * t])
    assert bike.n_features == 20


def test_target_logits_are_minus_plus_beta_u(bike: Bicycle) -> None:
    s = bike.sample_query_start(50, np.random.default_rng(3))
    u = 30 * s[:, 0] + 5 * s[:, 1] - 5 * s[:, 2] - 0.5 * s[:, 3]
    z = logits(bike.features(s), bike.target_theta)
    np.testing.assert_allclose(z, np.stack([-10 * u, 10 * u, 0 * u, 0 * u, 0 * u], axis=1),
                               atol=1e-12)


# ---- randomness ------------------------------------------------------------------------------
def test_same_seed_same_trajectory_other_seed_not(bike: Bicycle) -> None:
    starts = bike.sample_start(3, np.random.default_rng(0))
    run = lambda seed: rollout(bike, bike.target_theta, starts, 1, 200,  # noqa: E731
                               np.random.default_rng(seed)).states
    np.testing.assert_array_equal(run(1), run(1))
    assert not np.allclose(run(1), run(2))
    # the noise alone makes the runs differ: with the rider's noise off, same actions, same path
    quiet = Bicycle(noise=0.0)
    s = np.array([[0.01, 0.0, 0.0, 0.0, 0.0]])
    a = np.array([4])
    np.testing.assert_array_equal(quiet.step(s, a, np.random.default_rng(1)),
                                  quiet.step(s, a, np.random.default_rng(2)))
    assert not np.array_equal(bike.step(s, a, np.random.default_rng(1)),
                              bike.step(s, a, np.random.default_rng(2)))


# ---- behaviour -------------------------------------------------------------------------------
def test_target_balances_while_uniform_random_falls(bike: Bicycle) -> None:
    rng = np.random.default_rng(4)
    starts = bike.sample_start(20, rng)
    thetas = np.stack([bike.target_theta, np.zeros(bike.theta_shape)])
    alive = rollout(bike, thetas, starts, 1, 3000, rng).alive[:, :, 0]  # (2, 20, 3000)
    assert alive[0].all()  # the target never falls in 3000 steps (30 s)
    steps = alive[1].sum(-1)
    assert steps.max() < 300  # uniform random falls within 3 s (measured mean: about 107 steps)
    assert steps.min() > 30


def test_query_starts_are_near_balanced_and_recoverable(bike: Bicycle) -> None:
    rng = np.random.default_rng(5)
    starts = bike.sample_query_start(300, rng)
    box = np.array([math.pi / 150, 0.05, 0.05, 0.1, math.pi])
    assert np.all(np.abs(starts) <= box)
    assert np.all(np.abs(starts).max(0) > 0.9 * box)
    assert rollout(bike, bike.target_theta, starts, 1, bike.K, rng).alive.all()


def test_state_scale_matches_the_spread_of_K_step_runs(bike: Bicycle) -> None:
    rng = np.random.default_rng(6)
    starts = bike.sample_query_start(200, rng)
    thetas = np.stack([bike.target_theta, np.zeros(bike.theta_shape)])
    s = rollout(bike, thetas, starts, 1, bike.K, rng).states[:, :, 0]  # (2, 200, K+1, 5)
    dev = np.abs(s - s[:, :, :1])
    dev[..., 4] = np.abs((dev[..., 4] + np.pi) % (2 * np.pi) - np.pi)
    p90 = np.percentile(dev.reshape(-1, 5), 90, axis=0)
    ratio = p90 / bike.state_scale
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


# ---- contracts -------------------------------------------------------------------------------
@pytest.mark.parametrize("n", [1, 7])
def test_shapes(bike: Bicycle, n: int) -> None:
    rng = np.random.default_rng(0)
    s = bike.sample_query_start(n, rng)
    assert s.shape == (n, 5) and bike.sample_start(n, rng).shape == (n, 5)
    assert bike.features(s).shape == (n, 20)
    nxt = bike.step(s, np.arange(n) % 5, rng)
    assert nxt.shape == (n, 5) and nxt.dtype == np.float64
    assert bike.terminal(nxt).shape == (n,)
    assert bike.reward(s, nxt).shape == (n,)
    assert bike.action_values.shape == (5, 2)
    assert bike.target_theta.shape == bike.theta_shape == (5, 20)
    assert bike.state_scale.shape == (5,)


def test_bad_input_is_refused(bike: Bicycle) -> None:
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match=r"\(n, 5\).*\(3, 4\)"):
        bike.features(np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"\(n, 5\)"):
        bike.step(np.zeros(5), np.array([0]), rng)
    with pytest.raises(ValueError, match="finite.*nan"):
        bike.step(np.array([[0.0, np.nan, 0, 0, 0]]), np.array([0]), rng)
    with pytest.raises(ValueError, match="finite.*inf"):
        bike.terminal(np.array([[np.inf, 0, 0, 0, 0]]))
    with pytest.raises(ValueError, match="0..4"):
        bike.step(np.zeros((1, 5)), np.array([5]), rng)


def test_registry() -> None:
    bike = builtin_domain("bicycle")
    assert isinstance(bike, Bicycle) and bike.name == "bicycle"
    assert (bike.K, bike.T, bike.dt) == (300, 30000, 0.01)


def test_feature_scale_is_the_spread_at_the_query_starts_and_of_products_along_runs():
    """Bicycle.feature_scale's rounded values, measured again: the linear features' spread over
    P̂0, the products' and squares' over the states uniform-random policies visit in K steps."""
    from core.domains.base import Domain
    from core.rollout import rollout

    bike = Bicycle()
    rng = np.random.default_rng(0)
    at_start = Domain.feature_scale.fget(bike)  # the base class's rule: P̂0 only
    starts = bike.sample_query_start(256, rng)
    r = rollout(bike, np.zeros((1, *bike.theta_shape)), starts, 1, bike.K, rng)
    states = r.states[0, :, 0].reshape(-1, 5)
    live = np.concatenate([np.ones((256, 1), bool), r.actions[0, :, 0] >= 0], axis=1).reshape(-1)
    along = bike.features(states[live]).std(axis=0)
    linear = [0, 1, 2, 6, 7, 14, 17]
    expected = np.maximum(at_start, along)
    expected[linear] = at_start[linear]
    np.testing.assert_allclose(bike.feature_scale, expected, rtol=0.25)

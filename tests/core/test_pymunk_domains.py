"""The pymunk-built Cart-Pole and Acrobot against their closed-form twins and fine references.

Two references per domain:

- a *fine* one, the closed-form equations integrated with a step 200 (cart-pole) or 20 (acrobot)
  times smaller: as good as exact here. pymunk must follow it closely, which checks masses,
  moments, joint anchors, sign conventions and the state mapping;
- the closed-form domain itself (one explicit-Euler step of 0.02 s, or one RK4 step of 0.2 s):
  pymunk must stay within that integrator's own error of it.

Distances are max |Δ| / state_scale over all systems, steps and state dimensions, angles taken
modulo 2π.
"""

from __future__ import annotations

import pickle
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest

from core.domains import builtin_domain
from core.domains.acrobot import Acrobot
from core.domains.acrobot_pymunk import PymunkAcrobot
from core.domains.cart_pole import CartPole
from core.domains.cart_pole_pymunk import PymunkCartPole
from core.rollout import rollout

N = 100  # systems per comparison


def trajectory(domain, starts: np.ndarray, actions: np.ndarray, repeat: int = 1) -> np.ndarray:
    """States after each step ``(K, n, S)``; each action held for ``repeat`` steps of ``domain``."""
    rng = np.random.default_rng(0)
    s, out = starts, []
    for a in actions:
        for _ in range(repeat):
            s = domain.step(s, a, rng)
        out.append(s)
    return np.array(out)


def distance(a: np.ndarray, b: np.ndarray, scale: np.ndarray, angles: tuple[int, ...]) -> float:
    d = a - b
    for i in angles:
        d[..., i] = (d[..., i] + np.pi) % (2 * np.pi) - np.pi
    return float(np.max(np.abs(d) / scale))


def case(domain, starts: str, seed: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``N`` starts from P0 or P̂0 and ``K`` uniformly random actions per system."""
    rng = np.random.default_rng(seed)
    sample = domain.sample_start if starts == "P0" else domain.sample_query_start
    return sample(N, rng), rng.integers(0, domain.n_actions, (domain.K, N))


# ---- interface ------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "name, cls, base",
    [("cart_pole_pymunk", PymunkCartPole, CartPole), ("acrobot_pymunk", PymunkAcrobot, Acrobot)],
)
def test_same_domain_as_closed_form_but_step(name, cls, base) -> None:
    pm, cf = builtin_domain(name), base()
    assert type(pm) is cls and isinstance(pm, base) and pm.name == name
    assert (pm.K, pm.T, pm.dt, pm.state_names, pm.action_names) == (
        cf.K, cf.T, cf.dt, cf.state_names, cf.action_names
    )
    for attr in ("state_scale", "target_theta", "action_values"):
        np.testing.assert_array_equal(getattr(pm, attr), getattr(cf, attr))
    rng = np.random.default_rng(3)
    s, s2 = pm.sample_query_start(50, rng), cf.sample_query_start(50, np.random.default_rng(3))
    np.testing.assert_array_equal(s, s2)
    np.testing.assert_array_equal(pm.features(s), cf.features(s))
    np.testing.assert_array_equal(pm.terminal(s), cf.terminal(s))
    np.testing.assert_array_equal(pm.reward(s, s[::-1]), cf.reward(s, s[::-1]))


@pytest.mark.parametrize("cls", [PymunkCartPole, PymunkAcrobot])
@pytest.mark.parametrize("n", [0, 1, 9])
def test_step_shapes(cls, n: int) -> None:
    d = cls(substeps=5)
    rng = np.random.default_rng(0)
    s = d.sample_query_start(n, rng)
    out = d.step(s, rng.integers(0, 3, n), rng)
    assert out.shape == (n, 4) and out.dtype == np.float64 and np.all(np.isfinite(out))
    assert n == 0 or not np.array_equal(out, s)


@pytest.mark.parametrize("cls", [PymunkCartPole, PymunkAcrobot])
def test_step_is_pure_and_systems_do_not_interact(cls) -> None:
    """Same inputs, same outputs, to the bit, whatever ran before and whatever shares the batch.

    The first call builds a Space; the later calls of the same size reuse it after other
    states went through it, so this also checks that clearing the joints' impulses leaves
    nothing behind (without clearing, results differ by 1e-15 to 1e-4).
    """
    d = cls(substeps=10)
    rng = np.random.default_rng(5)
    s, a = d.sample_query_start(40, rng), rng.integers(0, 3, 40)
    first = d.step(s, a, np.random.default_rng(0))  # a fresh Space
    for n in (40, 7, 40):  # other states through the kept Spaces
        d.step(d.sample_query_start(n, rng), rng.integers(0, 3, n), rng)
    np.testing.assert_array_equal(d.step(s, a, np.random.default_rng(99)), first)
    alone = np.concatenate([d.step(s[i : i + 1], a[i : i + 1], rng) for i in (0, 17, 39)])
    np.testing.assert_array_equal(alone, first[[0, 17, 39]])
    perm = rng.permutation(40)
    np.testing.assert_array_equal(d.step(s[perm], a[perm], rng), first[perm])


@pytest.mark.parametrize("cls", [PymunkCartPole, PymunkAcrobot])
def test_step_is_safe_across_threads_and_pickles(cls) -> None:
    """Concurrent calls on one instance (cffi releases the GIL inside pymunk) and a pickled
    copy, as a worker process would get, give the serial results."""
    d = cls(substeps=10)
    rng = np.random.default_rng(6)
    jobs = [(d.sample_query_start(30, rng), rng.integers(0, 3, 30)) for _ in range(8)]
    serial = [d.step(s, a, rng) for s, a in jobs]
    with ThreadPoolExecutor(max_workers=4) as pool:
        threaded = list(pool.map(lambda job: d.step(job[0], job[1], rng), jobs))
    copy = pickle.loads(pickle.dumps(d))
    assert copy == d
    for s_out, t_out, (s, a) in zip(serial, threaded, jobs, strict=True):
        np.testing.assert_array_equal(t_out, s_out)
        np.testing.assert_array_equal(copy.step(s, a, rng), s_out)


@pytest.mark.parametrize("cls", [PymunkCartPole, PymunkAcrobot])
def test_bad_input_raises(cls) -> None:
    with pytest.raises(ValueError, match="substeps"):
        cls(substeps=0)
    with pytest.raises(ValueError, match="iterations"):
        cls(iterations=0)
    d, rng = cls(substeps=2), np.random.default_rng(0)
    with pytest.raises(ValueError, match="finite"):
        d.step(np.array([[0.0, np.nan, 0.0, 0.0]]), np.array([1]), rng)
    with pytest.raises(ValueError, match="shape"):
        d.step(np.zeros((2, 3)), np.array([1, 1]), rng)
    with pytest.raises(ValueError, match="0..2"):
        d.step(np.zeros((2, 4)), np.array([1, 3]), rng)


# ---- Cart-Pole ------------------------------------------------------------------------------
def test_cart_pole_follows_the_exact_dynamics() -> None:
    """pymunk (20 sub-steps of 1 ms) against Euler at τ/200, as good as exact here (its own
    error is 200 times smaller than the closed form's 0.37 below, about 2e-3).

    Tolerance 0.03: pymunk's semi-implicit Euler is first order in its sub-step h = 1 ms;
    measured 0.011 (0.051 with 5 sub-steps, 0.0033 with 50: error ∝ h). A wrong constant does
    not shrink with h: the pole's moment about its end instead of its centre gives 2.4, the
    force's sign flipped 6.8.
    """
    pm, fine = PymunkCartPole(), CartPole(tau=0.02 / 200)
    starts, actions = case(pm, "P_hat0")
    got = trajectory(pm, starts, actions)
    assert distance(got, trajectory(fine, starts, actions, repeat=200), pm.state_scale, ()) < 0.03


def test_cart_pole_stays_within_euler_error_of_closed_form() -> None:
    """pymunk against the closed-form CartPole over K = 20 steps, same starts and actions.

    The closed form takes one explicit-Euler step of τ = 0.02 s: first order, global error
    ≈ C τ. Its bound is ½ τ² Σ_k |θ̈| ≈ ½ · 0.02² · 20 · 30 rad/s² = 0.12 rad on θ (θ̈ reaches
    ~30 rad/s² once random pushes topple the pole), 0.57 in θ's scale of 0.21 rad. Measured
    over P̂0 starts with random actions: 0.37 (θ); tolerance 0.5 = C τ with C = 25 /s.
    That the gap IS Euler's error is checked by halving τ: a first-order error halves.
    """
    pm = PymunkCartPole()
    scale = pm.state_scale
    for starts_from in ("P0", "P_hat0"):
        starts, actions = case(pm, starts_from)
        got = trajectory(pm, starts, actions)
        gap = distance(got, trajectory(CartPole(), starts, actions), scale, ())
        gap_half = distance(got, trajectory(CartPole(tau=0.01), starts, actions, repeat=2), scale, ())
        assert gap < 0.5
        assert 1.7 < gap / gap_half < 2.3


def test_cart_pole_push_moves_cart_and_tips_pole_back() -> None:
    """From rest upright, +10 N accelerates the cart to +x and turns the pole to -θ."""
    s = PymunkCartPole().step(np.zeros((1, 4)), np.array([2]), np.random.default_rng(0))
    cf = CartPole().step(np.zeros((1, 4)), np.array([2]), np.random.default_rng(0))
    assert s[0, 1] > 0 and s[0, 3] < 0
    # one step from rest: both velocities are ẍ τ and θ̈ τ to first order
    np.testing.assert_allclose(s[0, [1, 3]], cf[0, [1, 3]], rtol=0.02)


def test_cart_pole_rollout_of_target_balances() -> None:
    """core.rollout drives the pymunk domain like any other; the target keeps the pole up."""
    d = PymunkCartPole(substeps=10)
    ro = rollout(d, d.target_theta, d.sample_start(20, np.random.default_rng(0)), 1, 50,
                 np.random.default_rng(1))
    assert ro.states.shape == (1, 20, 1, 51, 4)
    assert not d.terminal(ro.states[..., -1, :].reshape(-1, 4)).any()


# ---- Acrobot --------------------------------------------------------------------------------
def test_acrobot_follows_the_exact_dynamics_at_first_order() -> None:
    """pymunk against RK4 at 0.01 s (20 per step), from P0, K = 10 steps.

    pymunk's sub-steps are first order: 25 and 50 sub-steps measured 2.5e-3 and 1.3e-3, the
    default 100 (h = 2 ms) 6.4e-4. Tolerance 1e-3 for the default, and halving h must halve
    the error. A physics error does not shrink: I = 1/12 instead of 1 gives 0.69, the torque's
    sign flipped 0.40.
    """
    ref_dom = Acrobot(step_time=0.01)
    starts, actions = case(ref_dom, "P0")
    ref = trajectory(ref_dom, starts, actions, repeat=20)
    err = {
        sub: distance(trajectory(PymunkAcrobot(substeps=sub), starts, actions), ref,
                      ref_dom.state_scale, (0, 1))
        for sub in (25, 50, 100)
    }
    assert err[100] < 1e-3
    assert 1.7 < err[25] / err[50] < 2.3


def test_acrobot_stays_within_rk4_error_of_closed_form() -> None:
    """pymunk against the closed-form Acrobot (one RK4 step of 0.2 s) over K = 10 steps, P0.

    The gap is at most the sum of both integrators' errors: RK4 at 0.2 s measured 5.3e-4 from
    the fine reference, pymunk 6.4e-4 (previous test); measured gap 4.3e-4, tolerance 2e-3.
    From P̂0's fast spins (|θ̇2| up to 3π) RK4 at 0.2 s is itself off the exact ODE by up to 1.6
    in scaled units after one step, so only P0 makes the closed form a usable reference.
    """
    pm = PymunkAcrobot()
    starts, actions = case(pm, "P0")
    got = trajectory(pm, starts, actions)
    assert distance(got, trajectory(Acrobot(), starts, actions), pm.state_scale, (0, 1)) < 2e-3


def test_acrobot_torque_turns_the_knee_and_hanging_rest_is_rest() -> None:
    d = PymunkAcrobot()
    rng = np.random.default_rng(0)
    s = d.step(np.zeros((3, 4)), np.array([0, 1, 2]), rng)
    np.testing.assert_allclose(s[1], 0.0, atol=1e-12)  # hanging at rest, no torque: stays
    assert s[2, 3] > 0 > s[0, 3]  # +τ speeds θ2 up, -τ down
    np.testing.assert_allclose(s, Acrobot().step(np.zeros((3, 4)), np.array([0, 1, 2]), rng),
                               atol=2e-3)
    assert np.all(np.abs(s[:, :2]) <= np.pi)

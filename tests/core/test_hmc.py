import numpy as np
import pytest

from core.hmc import HMCState, effective_sample_size, hmc_step, leapfrog, sample


def _gaussian(sd):
    def fn(x):
        return -0.5 * ((x / sd) ** 2).sum(axis=1), -x / sd**2

    return fn


def test_leapfrog_is_reversible_and_nearly_conserves_energy():
    sd = np.array([0.5, 1.0, 2.0])
    fn = _gaussian(sd)
    rng = np.random.default_rng(0)
    x = rng.standard_normal((4, 3))
    lp, g = fn(x)
    p0 = rng.standard_normal((4, 3))
    eps = np.full((4, 1), 0.05)
    inv_mass = np.ones(3)
    end, p1 = leapfrog(HMCState(x, lp, g), p0, fn, eps, inv_mass, 40)
    h0 = 0.5 * (p0**2).sum(1) - lp
    h1 = 0.5 * (p1**2).sum(1) - end.logdensity
    assert np.all(np.abs(h1 - h0) < 0.01)
    back, p2 = leapfrog(end, -p1, fn, eps, inv_mass, 40)
    np.testing.assert_allclose(back.position, x, atol=1e-10)
    np.testing.assert_allclose(-p2, p0, atol=1e-10)


def test_harmonic_oscillator_closed_form():
    """For logp = -x²/2 and unit mass, x(t) = x0 cos t + p0 sin t."""
    fn = _gaussian(np.array([1.0]))
    x0, p0 = np.array([[1.0]]), np.array([[0.5]])
    lp, g = fn(x0)
    n, eps = 1000, 1e-3
    end, _ = leapfrog(HMCState(x0, lp, g), p0, fn, np.full((1, 1), eps), np.ones(1), n)
    t = n * eps
    assert end.position[0, 0] == pytest.approx(np.cos(t) + 0.5 * np.sin(t), abs=1e-6)


def test_samples_a_correlated_gaussian_with_known_moments():
    rng = np.random.default_rng(1)
    sd = np.array([0.05, 0.3, 1.0, 3.0])
    mean = np.array([1.0, -2.0, 0.0, 5.0])

    def fn(x):
        z = (x - mean) / sd
        return -0.5 * (z**2).sum(1), -z / sd

    res = sample(rng, rng.standard_normal((16, 4)), fn, n_warmup=200, n_samples=300,
                 n_steps=10, step_size=0.1, inv_mass=np.ones(4))
    draws = res.samples.reshape(-1, 4)
    ess = effective_sample_size(res.samples)
    se = sd / np.sqrt(ess)
    assert np.all(np.abs(draws.mean(0) - mean) < 4 * se)
    np.testing.assert_allclose(draws.std(0), sd, rtol=0.1)
    assert 0.6 < res.acceptance < 0.98
    assert res.ess > 500 and res.divergences == 0
    # the adapted mass matrix follows the target's scales
    assert np.argsort(res.inv_mass).tolist() == [0, 1, 2, 3]


def test_effective_sample_size_of_known_ar1_chain():
    """AR(1) with coefficient ρ has integrated autocorrelation time (1 + ρ)/(1 − ρ)."""
    rng = np.random.default_rng(2)
    rho, n, C = 0.8, 20_000, 4
    x = np.zeros((n, C, 1))
    e = rng.standard_normal((n, C, 1)) * np.sqrt(1 - rho**2)
    x[0] = rng.standard_normal((C, 1))
    for t in range(1, n):
        x[t] = rho * x[t - 1] + e[t]
    expected = n * C / ((1 + rho) / (1 - rho))
    assert effective_sample_size(x)[0] == pytest.approx(expected, rel=0.15)
    iid = rng.standard_normal((n, C, 1))
    assert effective_sample_size(iid)[0] == pytest.approx(n * C, rel=0.15)
    # too few draws per chain to estimate any autocorrelation: one per chain, not n per chain
    np.testing.assert_array_equal(effective_sample_size(iid[:3]), np.full(iid.shape[2], float(C)))


def test_accept_test_rejects_a_divergent_step():
    fn = _gaussian(np.array([1.0]))
    x = np.array([[0.0]])
    lp, g = fn(x)
    state, info = hmc_step(np.random.default_rng(0), HMCState(x, lp, g), fn, 100.0, np.ones(1), 5)
    assert not info.accepted[0] and info.divergent[0]
    assert state.position[0, 0] == 0.0


def test_same_seed_same_draws():
    fn = _gaussian(np.array([1.0, 2.0]))
    runs = [sample(np.random.default_rng(7), np.zeros((4, 2)), fn, n_warmup=10, n_samples=10,
                   n_steps=5, step_size=0.3, inv_mass=np.ones(2)).samples for _ in range(2)]
    np.testing.assert_array_equal(*runs)


def test_bad_settings_refused():
    with pytest.raises(ValueError, match="n_samples"):
        sample(np.random.default_rng(), np.zeros((2, 2)), _gaussian(np.ones(2)), n_warmup=1,
               n_samples=0, n_steps=1, step_size=0.1, inv_mass=np.ones(2))


def test_differential_evolution_moves_keep_the_target():
    """DE moves alone (red-black, with mode jumps) sample a Gaussian with the right moments."""
    from core.hmc import de_step, init_state

    sd = np.array([0.5, 1.0, 2.0, 3.0])
    mean = np.array([1.0, -1.0, 0.0, 2.0])

    def fn(x):
        return -0.5 * (((x - mean) / sd) ** 2).sum(1), -(x - mean) / sd**2

    rng = np.random.default_rng(0)
    state = init_state(3 * rng.standard_normal((16, 4)), fn)
    draws = []
    for t in range(3000):
        state, _ = de_step(rng, state, fn, 1.0 if rng.random() < 0.1 else 2.38 / np.sqrt(8))
        if t >= 500:
            draws.append(state.position)
    draws = np.concatenate(draws)
    np.testing.assert_allclose(draws.mean(0), mean, atol=0.15 * sd.max())
    np.testing.assert_allclose(draws.std(0), sd, rtol=0.1)

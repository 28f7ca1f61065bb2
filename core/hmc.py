"""Hamiltonian (hybrid) Monte Carlo over a batch of independent chains.

Shaped after blackjax's kernels: a pure :func:`hmc_step` maps ``(rng, state) -> (state, info)``;
:class:`HMCState` holds only what the next step needs; :class:`HMCInfo` the diagnostics.
All C chains move together so that one call of the log density evaluates C positions at once.

The log density must be a deterministic function of the position (``logdensity_fn(x (C, P)) ->
(logp (C,), grad (C, P))``). For the TPQ posterior that holds because the Monte-Carlo
likelihood is frozen for a whole sampling run (:class:`core.likelihood.ISLikelihood`), so every
leapfrog step and the accept test see the same function and detailed balance is exact for it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = [
    "HMCState",
    "HMCInfo",
    "SampleResult",
    "init_state",
    "leapfrog",
    "hmc_step",
    "de_step",
    "sample",
    "effective_sample_size",
    "regularised_variance",
    "regularised_covariance",
]

LogDensityFn = Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class HMCState:
    """``position (C, P)``, ``logdensity (C,)``, ``grad (C, P)``."""

    position: np.ndarray
    logdensity: np.ndarray
    grad: np.ndarray


@dataclass(frozen=True)
class HMCInfo:
    """Per chain: ``acceptance (C,)`` = min(1, exp(−ΔH)), ``accepted (C,)``, ``energy_change (C,)``,
    ``divergent (C,)`` (ΔH > 1000 or non-finite)."""

    acceptance: np.ndarray
    accepted: np.ndarray
    energy_change: np.ndarray
    divergent: np.ndarray


def init_state(position: np.ndarray, logdensity_fn: LogDensityFn) -> HMCState:
    position = np.asarray(position, dtype=np.float64)
    if position.ndim != 2:
        raise ValueError(f"positions must be (C, P), got {position.shape}")
    logp, grad = logdensity_fn(position)
    return HMCState(position, logp, grad)


def _velocity(p: np.ndarray, inv_mass: np.ndarray) -> np.ndarray:
    """dx/dt = M⁻¹ p for a diagonal ``(P,)`` or dense ``(P, P)`` inverse mass."""
    return p * inv_mass if inv_mass.ndim == 1 else p @ inv_mass


def _kinetic(p: np.ndarray, inv_mass: np.ndarray) -> np.ndarray:
    """½ pᵀ M⁻¹ p per chain: ``(C, P)`` -> ``(C,)``."""
    return 0.5 * (p * _velocity(p, inv_mass)).sum(axis=1)


def _draw_momentum(rng: np.random.Generator, shape: tuple[int, int], inv_mass: np.ndarray) -> np.ndarray:
    """p ~ N(0, M): with M⁻¹ = L Lᵀ, p = L⁻ᵀ z (rows: zᵀ L⁻¹)."""
    z = rng.standard_normal(shape)
    if inv_mass.ndim == 1:
        return z / np.sqrt(inv_mass)
    chol = np.linalg.cholesky(inv_mass)
    return np.linalg.solve(chol.T, z.T).T


def leapfrog(
    state: HMCState,
    momentum: np.ndarray,
    logdensity_fn: LogDensityFn,
    step_size: np.ndarray,
    inv_mass: np.ndarray,
    n_steps: int,
) -> tuple[HMCState, np.ndarray]:
    """``n_steps`` velocity-Verlet steps; ``step_size`` is ``(C, 1)``. Returns the end state and
    momentum ``(C, P)``."""
    x, g = state.position, state.grad
    p = momentum + 0.5 * step_size * g
    logp = state.logdensity
    for i in range(n_steps):
        x = x + step_size * _velocity(p, inv_mass)
        logp, g = logdensity_fn(x)
        if i < n_steps - 1:
            p = p + step_size * g
    p = p + 0.5 * step_size * g
    return HMCState(x, logp, g), p


def hmc_step(
    rng: np.random.Generator,
    state: HMCState,
    logdensity_fn: LogDensityFn,
    step_size: float | np.ndarray,
    inv_mass: np.ndarray,
    n_steps: int,
) -> tuple[HMCState, HMCInfo]:
    """One HMC transition of every chain: Gaussian momentum, leapfrog, Metropolis accept.

    ``inv_mass`` is the inverse mass matrix, diagonal ``(P,)`` or dense ``(P, P)`` (e.g. the
    previous posterior's covariance, which undoes its correlations); ``step_size`` scalar or
    ``(C,)``.
    """
    C, P = state.position.shape
    eps = np.broadcast_to(np.asarray(step_size, dtype=np.float64), (C,))[:, None]
    momentum = _draw_momentum(rng, (C, P), inv_mass)
    kinetic0 = _kinetic(momentum, inv_mass)
    new, p = leapfrog(state, momentum, logdensity_fn, eps, inv_mass, n_steps)
    kinetic1 = _kinetic(p, inv_mass)
    delta = (kinetic1 - new.logdensity) - (kinetic0 - state.logdensity)
    delta = np.where(np.isfinite(delta), delta, np.inf)
    acceptance = np.exp(-np.maximum(delta, 0.0))
    accepted = rng.random(C) < acceptance
    keep = accepted[:, None]
    out = HMCState(
        np.where(keep, new.position, state.position),
        np.where(accepted, new.logdensity, state.logdensity),
        np.where(keep, new.grad, state.grad),
    )
    return out, HMCInfo(acceptance, accepted, delta, delta > 1000.0)


def de_step(
    rng: np.random.Generator,
    state: HMCState,
    logdensity_fn: LogDensityFn,
    gamma: float,
) -> tuple[HMCState, np.ndarray]:
    """A differential-evolution move of the chains (ter Braak 2006), red-black so it is exact.

    The chains are split into two halves; each chain of one half proposes
    x' = x + γ (x_j − x_k) + e, with j ≠ k from the OTHER half and e tiny noise, and accepts
    with min(1, π(x')/π(x)). Given the other half the proposal is symmetric, so every half-step
    leaves the product of the chains' targets invariant. With γ = 1 a chain can jump to where
    another chain stands, which lets chains stuck in a minor mode reach the others (HMC alone
    cannot cross the valleys between modes). Returns the new state and ``accepted (C,)``.
    """
    x, logp, grad = state.position.copy(), state.logdensity.copy(), state.grad.copy()
    C, P = x.shape
    accepted = np.zeros(C, dtype=bool)
    halves = (np.arange(0, C, 2), np.arange(1, C, 2))
    for me, other in (halves, halves[::-1]):
        if len(other) < 2 or len(me) == 0:
            continue
        pick = np.array([rng.choice(other, 2, replace=False) for _ in me])
        scale = 1e-4 * np.abs(x[other]).mean()
        prop = x[me] + gamma * (x[pick[:, 0]] - x[pick[:, 1]]) + scale * rng.standard_normal((len(me), P))
        lp_new, g_new = logdensity_fn(prop)
        ok = np.log(rng.random(len(me))) < np.where(np.isfinite(lp_new), lp_new - logp[me], -np.inf)
        idx = me[ok]
        x[idx], logp[idx], grad[idx] = prop[ok], lp_new[ok], g_new[ok]
        accepted[idx] = True
    return HMCState(x, logp, grad), accepted


@dataclass(frozen=True)
class SampleResult:
    """Draws ``samples (n, C, P)`` with ``logdensity (n, C)``, the final ``state``, the adapted
    ``step_size`` and ``inv_mass`` (``(P,)`` or ``(P, P)``), and diagnostics of the sampling."""

    samples: np.ndarray
    logdensity: np.ndarray
    state: HMCState
    step_size: float
    inv_mass: np.ndarray
    acceptance: float
    divergences: int
    ess: float


def sample(
    rng: np.random.Generator,
    position: np.ndarray,
    logdensity_fn: LogDensityFn,
    *,
    n_warmup: int,
    n_samples: int,
    n_steps: int,
    step_size: float,
    inv_mass: np.ndarray,
    target_accept: float = 0.8,
    adapt_mass: bool = True,
    de_jump: float = 0.0,
) -> SampleResult:
    """Warm-up (step size by dual averaging, Hoffman & Gelman 2014 §3.2; diagonal mass from the
    spread of the chains at the end) then ``n_samples`` transitions of every chain.

    ``position (C, P)``: the chains' starting points, e.g. the previous posterior's last draws.
    The integration time is jittered (step size × U[0.8, 1.2]) against periodic orbits. With
    ``de_jump > 0`` every transition is followed by a differential-evolution move
    (:func:`de_step`), with γ = 1 (a mode jump) with probability ``de_jump``, else the
    random-walk scale 2.38/√(2P).
    """
    if n_samples < 1 or n_warmup < 0 or n_steps < 1 or step_size <= 0:
        raise ValueError(
            f"need n_samples >= 1, n_warmup >= 0, n_steps >= 1, step_size > 0; got "
            f"{n_samples}, {n_warmup}, {n_steps}, {step_size}"
        )
    inv_mass = np.asarray(inv_mass, dtype=np.float64)
    state = init_state(position, logdensity_fn)
    C = state.position.shape[0]
    log_eps, log_eps_bar, h_bar = np.log(step_size), np.log(step_size), 0.0
    mu = np.log(10.0 * step_size)
    P = state.position.shape[1]

    def de(state: HMCState) -> HMCState:
        if de_jump <= 0 or C < 4:
            return state
        gamma = 1.0 if rng.random() < de_jump else 2.38 / np.sqrt(2.0 * P)
        return de_step(rng, state, logdensity_fn, gamma)[0]

    for t in range(1, n_warmup + 1):
        jitter = rng.uniform(0.8, 1.2, C)
        state, info = hmc_step(rng, state, logdensity_fn, np.exp(log_eps) * jitter, inv_mass, n_steps)
        state = de(state)
        h_bar += (target_accept - info.acceptance.mean() - h_bar) / (t + 10.0)
        log_eps = mu - np.sqrt(t) / 0.05 * h_bar
        eta = t ** -0.75
        log_eps_bar = eta * log_eps + (1.0 - eta) * log_eps_bar
        if adapt_mass and inv_mass.ndim == 1 and t == n_warmup // 2 and C >= 4:
            # a mass matrix from the chains' spread; it changes the scale, so restart averaging
            inv_mass = regularised_variance(state.position)
            h_bar, mu = 0.0, log_eps + np.log(10.0)
    eps = float(np.exp(log_eps_bar)) if n_warmup else float(step_size)
    samples = np.empty((n_samples,) + state.position.shape)
    logds = np.empty((n_samples, C))
    acc, div = 0.0, 0
    for i in range(n_samples):
        jitter = rng.uniform(0.8, 1.2, C)
        state, info = hmc_step(rng, state, logdensity_fn, eps * jitter, inv_mass, n_steps)
        state = de(state)
        samples[i], logds[i] = state.position, state.logdensity
        acc += info.acceptance.mean()
        div += int(info.divergent.sum())
    ess = effective_sample_size(samples)
    return SampleResult(
        samples, logds, state, eps, inv_mass, acc / n_samples, div, float(np.min(ess))
    )


def regularised_variance(draws: np.ndarray) -> np.ndarray:
    """Per-dimension variance of ``draws (n, P)`` shrunk towards 1e-3 as Stan does for its
    diagonal mass matrix: ``(n / (n + 5)) var + 1e-3 (5 / (n + 5))`` -> ``(P,)``."""
    n = len(draws)
    return (n / (n + 5.0)) * draws.var(axis=0) + 1e-3 * (5.0 / (n + 5.0))


def regularised_covariance(draws: np.ndarray) -> np.ndarray:
    """Covariance of ``draws (n, P)`` shrunk towards its diagonal (weight P / (n + P), so few
    draws in many dimensions stay well conditioned), then Stan's ridge -> ``(P, P)``."""
    n, P = draws.shape
    cov = np.cov(draws, rowvar=False).reshape(P, P)
    lam = P / (n + P)
    cov = (1.0 - lam) * cov + lam * np.diag(np.diag(cov))
    return (n / (n + 5.0)) * cov + 1e-3 * (5.0 / (n + 5.0)) * np.eye(P)


def effective_sample_size(samples: np.ndarray) -> np.ndarray:
    """Multi-chain effective sample size per dimension (Geyer's initial positive sequence on the
    chain-averaged autocorrelation, as in Stan): ``samples (n, C, P)`` -> ``(P,)``.

    With fewer than 4 draws per chain no autocorrelation can be estimated; then each chain
    counts as one draw (C), not as n independent ones, which would overstate warm chains.
    """
    n, C, P = samples.shape
    if n < 4:
        return np.full(P, float(C))
    x = samples - samples.mean(axis=0)
    # autocovariance per chain by FFT, averaged over chains
    nfft = 1 << int(np.ceil(np.log2(2 * n)))
    fx = np.fft.rfft(x, nfft, axis=0)
    acov = np.fft.irfft(fx * np.conj(fx), nfft, axis=0)[:n] / n  # (n, C, P)
    chain_var = acov[0] * n / (n - 1.0)
    w = chain_var.mean(axis=0)  # within-chain variance (P,)
    between = samples.mean(axis=0).var(axis=0, ddof=1) if C > 1 else np.zeros(P)
    var_plus = w * (n - 1.0) / n + between
    var_plus = np.where(var_plus > 0, var_plus, 1.0)
    rho = 1.0 - (w - acov.mean(axis=1)) / var_plus  # (n, P)
    rho[0] = 1.0
    # sum rho in pairs while the pair sums stay positive (initial positive sequence)
    m = (n - 1) // 2
    pairs = rho[0 : 2 * m : 2] + rho[1 : 2 * m + 1 : 2]  # (m, P)
    positive = np.cumprod(pairs > 0, axis=0).astype(bool)
    tau = -1.0 + 2.0 * np.where(positive, pairs, 0.0).sum(axis=0)
    tau = np.maximum(tau, 1.0 / np.log10(max(n * C, 10)))
    return n * C / tau

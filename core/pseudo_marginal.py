"""The pseudo-marginal likelihood of the SMC engine (``LearnerConfig.smc_pseudo_marginal``):
each particle keeps the random numbers of its rollouts, answer by answer.

The paper's likelihood Π_j Φ(±f*_j / c) needs d(ξ, θ), an expectation over runs of θ, which the
SMC engine estimates from ``smc_rollouts`` runs per particle and answer. Plugging the estimate
into Φ and re-estimating it at every Metropolis move (Monte Carlo within Metropolis, the default)
targets neither the posterior nor any fixed density: log Φ is concave and steep on the wrong
side, so a policy whose runs vary is judged by the average of log Φ of a noisy f̂*, far below
log Φ of its f*, and the particles drift to nearly deterministic, large-|θ| policies whose runs
do not vary (tests/core/test_pseudo_marginal.py shows it on the line walk).

Here the answers' likelihood is an explicit function L̂(θ, U) = Π_j L̂_j(θ, U_j) of θ and of
auxiliary random numbers U_j, one block per answer: the uniforms that choose the actions of the
``smc_rollouts`` runs of θ from query j's start. With the plug-in estimator
L̂_j = λ/2 + (1 − λ) Φ(±f̂*_j / c) its expectation over U_j is the likelihood of a person who
judges each query by ``smc_rollouts`` runs of θ, E L̂_j(θ, U_j) = P(y_j | θ) (under a Gaussian
f̂*, Φ(f*_j / sqrt(c² + Var f̂*_j))). The particles live on (θ, U) and target

    π_n(θ, U) ∝ prior(θ) Π_{j<n} L̂_j(θ, U_j) q(U_j),  q uniform,

whose θ-marginal is ∝ prior(θ) Π_j E L̂_j(θ, U_j) exactly (Andrieu & Roberts 2009), however few
the rollouts. Two Metropolis kernels leave it invariant:

- a θ-move with every U_j kept: the proposal is rolled out with the particle's own random
  numbers (common random numbers by construction, so similar policies act alike and the
  acceptance does not collapse as that of an independent re-estimate does);
- a U-refresh per answer: fresh U'_j for every j, each accepted on its own with probability
  min(1, L̂_j(θ, U'_j) / L̂_j(θ, U_j)) (the target factorises over the answers, so these are
  independent exact Gibbs-type updates), which keeps a lucky estimate from sticking.

A new answer's block is drawn fresh and weights the particle by its L̂_j (an unbiased random
weight). Exact where the dynamics are deterministic given the actions (the three small domains'
are): a domain that draws noise in ``step`` gets fresh noise at every evaluation, which is then
Monte Carlo within Metropolis for that part.

U_j is stored as one 64-bit key per particle and answer and expanded to uniforms by splitmix64
(:func:`key_uniforms`), so a posterior carries N × n keys, not the uniforms. Pure functions.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.domains.base import Domain
from core.likelihood import _action_distances, _dissimilarity, _query_arrays, probit_log_likelihood
from core.policy import probs

__all__ = ["key_uniforms", "new_keys", "keyed_rollouts", "answer_log_likelihoods"]

_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)


def new_keys(shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    """Fresh keys ``shape`` uint64 from ``rng`` (one per particle and answer)."""
    return rng.integers(0, 2**63, size=shape, dtype=np.int64).astype(np.uint64)


def key_uniforms(keys: np.ndarray, count: int) -> np.ndarray:
    """``count`` uniforms in [0, 1) per key: ``keys (...)`` uint64 -> ``(..., count)`` float64,
    the splitmix64 sequence seeded by each key (the same key, the same numbers)."""
    with np.errstate(over="ignore"):
        z = (np.asarray(keys, dtype=np.uint64)[..., None]
             + (np.arange(1, count + 1, dtype=np.uint64) * _GOLDEN))
        z = (z ^ (z >> np.uint64(30))) * _M1
        z = (z ^ (z >> np.uint64(27))) * _M2
        z ^= z >> np.uint64(31)
    return (z >> np.uint64(11)).astype(np.float64) * 2.0**-53


def keyed_rollouts(domain: Domain, thetas: np.ndarray, starts: np.ndarray,
                   uniforms: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Runs of every policy from every start with the actions chosen by given uniforms, as
    :func:`core.rollout.rollout` runs them (inverse-CDF actions, absorbing terminal states whose
    later actions are ``-1``): ``thetas (P, A, F)``, ``starts (Q, S)``, ``uniforms (P, Q, N, K)``
    -> states ``(P, Q, N, K+1, S)`` and actions ``(P, Q, N, K)``. ``rng`` only for the
    dynamics' own noise, if any (the small domains have none)."""
    P, Q, N, K = uniforms.shape
    A, F = domain.theta_shape
    S = starts.shape[-1]
    n = P * Q * N
    s = np.broadcast_to(starts[None, :, None], (P, Q, N, S)).reshape(n, S).copy()
    states = np.empty((K + 1, n, S))
    actions = np.full((K, n), -1, dtype=np.int64)
    states[0] = s
    live = ~domain.terminal(s)
    u = uniforms.reshape(n, K)
    for k in range(K):
        p = probs(domain.features(s).reshape(P, Q * N, F), thetas).reshape(n, A)
        cdf = np.cumsum(p[:, :-1], axis=1)
        a = (u[:, k, None] >= cdf).sum(axis=1, dtype=np.int64)
        s_next = np.asarray(domain.step(s, a, rng), dtype=np.float64)
        s = np.where(live[:, None], s_next, s)
        actions[k] = np.where(live, a, -1)
        states[k + 1] = s
        live &= ~domain.terminal(s)
    return (np.moveaxis(states, 0, 1).reshape(P, Q, N, K + 1, S),
            actions.T.reshape(P, Q, N, K))


def answer_log_likelihoods(domain: Domain, thetas: np.ndarray, queries: Sequence,
                           y: np.ndarray, keys: np.ndarray, n_rollouts: int,
                           sigma_r: float | np.ndarray, scale: np.ndarray, lapse: float,
                           rng: np.random.Generator, noise_aware: bool = False) -> np.ndarray:
    """log L̂_j(θ, U_j) of every answer under every policy: ``thetas (P, A, F)``, D ``queries``
    with ``y (D,)``, ``keys (P, D)`` (each policy's random numbers for each answer) ->
    ``(P, D)``. L̂_j = λ/2 + (1 − λ) Φ(±f̂*_j / c), f̂* from ``n_rollouts`` runs (with
    ``noise_aware`` Φ(f̂*/sqrt(c² + v̂)) as :func:`core.likelihood.monte_carlo_log_likelihood`);
    ``sigma_r`` one c or each policy's ``(P,)``. ``rng`` as in :func:`keyed_rollouts`."""
    P, D = keys.shape
    if D == 0:
        return np.zeros((P, D))
    starts, qstates, qactions = _query_arrays(queries)
    K = qstates.shape[-2] - 1
    distances = _action_distances(domain)
    c = sigma_r if np.ndim(sigma_r) == 0 else np.asarray(sigma_r)[:, None]
    uniforms = key_uniforms(keys, n_rollouts * K).reshape(P, D, n_rollouts, K)
    r_states, r_actions = keyed_rollouts(domain, thetas, starts, uniforms, rng)
    f = _dissimilarity(r_states[:, :, :, None], r_actions[:, :, :, None],
                       qstates[None, :, None], qactions[None, :, None], scale, distances)
    g = f[..., 1] - f[..., 0]  # (P, D, N): f(ξ_B, ξ*) − f(ξ_A, ξ*)
    f_hat = g.mean(axis=2)
    if noise_aware and n_rollouts >= 2:
        z = f_hat / np.sqrt(c * c + g.var(axis=2, ddof=1) / n_rollouts)
    else:
        z = f_hat / c
    # each answer alone: probit_log_likelihood sums over its last axis
    return probit_log_likelihood(z[..., None], y[:, None], lapse)[0]

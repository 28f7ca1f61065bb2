"""A tiny deterministic domain whose K-step action sequences can all be enumerated.

A walker on a line: state (x,), actions -1 / +1 move it by that much; features (1, x); nothing
is terminal; the reward basis of the outcome model is (x, x²/4) of the position reached. With A = 2 and K = 3 there are 8 action sequences, so d(ξ, θ) and ∇d are exact sums.
"""

from __future__ import annotations

import itertools

import numpy as np

from core.domains.base import Domain
from core.likelihood import dissimilarity
from core.policy import log_probs
from core.protocol import automated_session


class LineWalk(Domain):
    name = "line_walk"
    state_names = ("x",)
    action_names = ("left", "right")
    reward_basis_names = ("position", "position_sq")
    K = 3
    T = 10
    dt = 0.1

    @property
    def action_values(self) -> np.ndarray:
        return np.array([[-1.0], [1.0]])

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([1.0])

    @property
    def target_theta(self) -> np.ndarray:
        return np.array([[0.0, 0.5], [0.0, -0.5]])

    def features(self, states):
        return np.stack([np.ones(len(states)), states[:, 0]], axis=1)

    def step(self, states, actions, rng):
        return states + (2.0 * actions - 1.0)[:, None]

    def terminal(self, states):
        return np.zeros(len(states), dtype=bool)

    def reward(self, states, next_states):
        return -np.abs(next_states[:, 0])

    def reward_basis(self, states, actions, next_states):
        x = next_states[:, 0]
        return np.stack([x, x * x / 4.0], axis=1)

    def progress(self, states):
        return -np.abs(states[:, 0])

    def sample_start(self, n, rng):
        return rng.uniform(-1, 1, (n, 1))


def enumerate_paths(domain: LineWalk, theta: np.ndarray, start: np.ndarray, K: int):
    """All action sequences: states (2^K, K+1, 1), actions (2^K, K), log P (2^K,),
    ∇ log P (2^K, A, F)."""
    seqs = np.array(list(itertools.product(range(2), repeat=K)), dtype=np.int64)
    n = len(seqs)
    states = np.empty((n, K + 1, 1))
    states[:, 0] = start
    logp = np.zeros(n)
    grad = np.zeros((n,) + theta.shape)
    for k in range(K):
        phi = domain.features(states[:, k])
        lp = log_probs(phi, theta)
        logp += lp[np.arange(n), seqs[:, k]]
        p = np.exp(lp)
        onehot = np.eye(2)[seqs[:, k]]
        grad += (onehot - p)[:, :, None] * phi[:, None, :]
        states[:, k + 1] = domain.step(states[:, k], seqs[:, k], None)
    return states, seqs, logp, grad


def walk_log_prob(delta: np.ndarray, xs: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Σ_k log π(a_k|x_k) in closed form, log σ(±δ·(1, x_k)) with δ = θ_right − θ_left (two
    actions make π depend on θ only through δ): ``delta (P, 2)``, positions ``xs`` and
    ``actions`` ``(..., K)`` -> ``(P, ...)``."""
    d = delta.reshape((len(delta),) + (1,) * xs.ndim + (2,))
    u = d[..., 0] + d[..., 1] * xs
    return np.where(actions == 1, -np.logaddexp(0, -u), -np.logaddexp(0, u)).sum(-1)


def exact_d_and_grad(domain, theta, start, states, actions):
    """Exact d(ξ, θ) and ∇_θ d by enumeration."""
    K = actions.shape[0]
    ps, pa, logp, glogp = enumerate_paths(domain, theta, start, K)
    f = dissimilarity(domain, ps, pa, states, actions)
    w = np.exp(logp)
    return float((w * f).sum()), (w[:, None, None] * f[:, None, None] * glogp).sum(axis=0)


def exact_d(domain, thetas, start, states, actions) -> np.ndarray:
    """Exact d(ξ, θ) by enumeration for each of ``thetas (P, A, F)`` -> ``(P,)``: the walk is
    deterministic given its actions, so the 2^K paths and their dissimilarities are θ's for
    every θ, and only their probabilities are computed per θ."""
    K = actions.shape[0]
    ps, pa, _, _ = enumerate_paths(domain, thetas[0], start, K)
    f = dissimilarity(domain, ps, pa, states, actions)                    # (2^K,)
    phi = np.stack([domain.features(ps[:, k]) for k in range(K)], axis=1)  # (2^K, K, F)
    logits = np.einsum("paf,nkf->pnka", thetas, phi)
    logp = logits - np.logaddexp.reduce(logits, axis=-1, keepdims=True)
    path = np.take_along_axis(logp, pa[None, :, :, None], axis=-1)[..., 0].sum(-1)  # (P, 2^K)
    return np.exp(path) @ f


def exact_log_likelihood(domain, thetas, queries, y, sigma_r=1.0):
    """Exact log P(D|θ) by enumeration for each of ``thetas (P, A, F)`` -> ``(P,)``."""
    from core.likelihood import probit_log_likelihood

    thetas = np.asarray(thetas, dtype=float)
    z = np.stack([(exact_d(domain, thetas, q.start, q.states[1], q.actions[1])
                   - exact_d(domain, thetas, q.start, q.states[0], q.actions[0])) / sigma_r
                  for q in queries], axis=1)
    return probit_log_likelihood(z, np.asarray(y))[0]


def automated_answers(domain, config, expert, n: int, seed: int = 0):
    """The n queries of a Random session answered by ``expert`` (:mod:`core.protocol`'s
    session, as ``tpq run``) and their answers: ``(queries, choices)``."""
    qs, cs = [], []
    for _, _, q, c in automated_session(domain, config, "random", seed, n, expert):
        if q is not None:
            qs.append(q)
            cs.append(c)
    return qs, cs

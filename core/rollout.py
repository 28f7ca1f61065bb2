"""The one place that rolls out softmax policies in a domain.

Everything that simulates a policy goes through here: the likelihood's rollouts, the query
selectors, the automated expert, evaluation of returns and the replays of learned policies.
All systems are stepped together as one batch; the only Python loop is over time steps.

A terminal state is absorbing: it is frozen, its later actions are recorded as ``-1`` (whose
action vector is taken as zero by :func:`core.likelihood.dissimilarity`) and they contribute no
score.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.domains.base import Domain, check_states
from core.policy import check_theta, probs, sample_actions

__all__ = ["Rollouts", "rollout", "episode_returns"]


@dataclass(frozen=True)
class Rollouts:
    """A batch of K-step trajectories with batch shape ``B = (P, Q, N)``.

    - ``states``: ``(*B, K+1, S)`` float64, s_0 .. s_K
    - ``actions``: ``(*B, K)`` int64, a_0 .. a_{K-1}; ``-1`` once the system is terminal
    - ``score``: ``(*B, A, F)`` float64, Σ_k ∇_θ log π(a_k|s_k,θ) over live steps, or ``None``
    """

    states: np.ndarray
    actions: np.ndarray
    score: np.ndarray | None = None

    @property
    def alive(self) -> np.ndarray:
        """``(*B, K)`` bool: step k was taken from a live state."""
        return self.actions >= 0


def _as_batch(domain: Domain, thetas: np.ndarray, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    thetas = check_theta(thetas, domain.theta_shape, "thetas")
    if thetas.ndim == 2:
        thetas = thetas[None]
    if thetas.ndim != 3:
        raise ValueError(f"thetas must be (P, A, F) or (A, F), got {thetas.shape}")
    starts = np.asarray(starts, dtype=np.float64)
    if starts.ndim == 2:
        starts = np.broadcast_to(starts, (len(thetas),) + starts.shape)
    if starts.ndim != 3 or starts.shape[0] != len(thetas):
        raise ValueError(
            f"starts must be (Q, S) or (P={len(thetas)}, Q, S), got {starts.shape}"
        )
    check_states(domain, starts.reshape(-1, starts.shape[-1]), "start states")
    return thetas, starts


def rollout(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    n_samples: int,
    steps: int,
    rng: np.random.Generator,
    *,
    with_score: bool = False,
) -> Rollouts:
    """Roll out every policy from every start state ``n_samples`` times for ``steps`` steps.

    ``thetas``: ``(P, A, F)`` (or one ``(A, F)``, P = 1); ``starts``: ``(Q, S)`` shared by all
    policies or ``(P, Q, S)`` one set per policy. Returns :class:`Rollouts` with batch shape
    ``(P, Q, n_samples)``.
    """
    if n_samples < 1 or steps < 0:
        raise ValueError(f"n_samples must be >= 1 and steps >= 0, got {n_samples}, {steps}")
    thetas, starts = _as_batch(domain, thetas, starts)
    P, Q, S = starts.shape
    N = n_samples
    A, F = domain.theta_shape
    s = np.repeat(starts, N, axis=1).reshape(P * Q * N, S)
    states = np.empty((steps + 1, P * Q * N, S))
    actions = np.empty((steps, P * Q * N), dtype=np.int64)
    states[0] = s
    live = ~domain.terminal(s)
    score = np.zeros((P, A, Q * N, F)) if with_score else None
    for k in range(steps):
        phi = domain.features(s).reshape(P, Q * N, F)
        p = probs(phi, thetas)  # (P, QN, A)
        a = sample_actions(p, rng).reshape(-1)
        if with_score:
            onehot = np.zeros_like(p)
            np.put_along_axis(onehot, a.reshape(P, Q * N, 1), 1.0, axis=-1)
            w = (onehot - p) * live.reshape(P, Q * N, 1)
            score += np.swapaxes(w, 1, 2)[..., None] * phi[:, None]
        s_next = domain.step(s, a, rng)
        s = np.where(live[:, None], s_next, s)
        actions[k] = np.where(live, a, -1)
        states[k + 1] = s
        live &= ~domain.terminal(s)
    out_states = np.moveaxis(states, 0, 1).reshape(P, Q, N, steps + 1, S)
    out_actions = actions.T.reshape(P, Q, N, steps)
    if score is not None:
        score = np.moveaxis(score.reshape(P, A, Q, N, F), 1, 3)  # (P, Q, N, A, F)
    return Rollouts(out_states, out_actions, score)


def episode_returns(
    domain: Domain,
    thetas: np.ndarray,
    n_episodes: int,
    rng: np.random.Generator,
    *,
    horizon: int | None = None,
) -> np.ndarray:
    """Undiscounted return of ``n_episodes`` episodes from P0 per policy.

    ``thetas``: ``(P, A, F)`` or ``(A, F)`` -> ``(P, n_episodes)`` float64. A policy given as
    ``None`` rows is not supported; for the uniform-random policy pass zeros. Episodes run for
    ``horizon`` (default ``domain.T``) steps; steps spent in an absorbing state earn
    ``domain.terminal_reward``. States are not stored, so long horizons cost no memory.
    """
    T = domain.T if horizon is None else int(horizon)
    if n_episodes < 1 or T < 1:
        raise ValueError(f"n_episodes and horizon must be >= 1, got {n_episodes}, {T}")
    thetas = check_theta(thetas, domain.theta_shape, "thetas")
    if thetas.ndim == 2:
        thetas = thetas[None]
    P = len(thetas)
    A, F = domain.theta_shape
    s = domain.sample_start(P * n_episodes, rng)
    live = ~domain.terminal(s)
    total = np.zeros(P * n_episodes)
    for _ in range(T):
        phi = domain.features(s).reshape(P, n_episodes, F)
        a = sample_actions(probs(phi, thetas), rng).reshape(-1)
        s_next = domain.step(s, a, rng)
        total += np.where(live, domain.reward(s, s_next), domain.terminal_reward(s))
        s = np.where(live[:, None], s_next, s)
        live &= ~domain.terminal(s)
    return total.reshape(P, n_episodes)

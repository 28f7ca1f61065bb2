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
from core.policy import check_theta, probs, sample_actions, softmax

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


def _as_batch(
    domain: Domain, thetas: np.ndarray, starts: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    thetas = check_theta(thetas, domain.theta_shape, "thetas")
    if thetas.ndim == 2:
        thetas = thetas[None]
    if thetas.ndim != 3:
        raise ValueError(f"thetas must be (P, A, F) or (A, F), got {thetas.shape}")
    starts = np.asarray(starts, dtype=np.float64)
    if starts.ndim == 2:
        starts = np.broadcast_to(starts, (len(thetas),) + starts.shape)
    if starts.ndim != 3 or starts.shape[0] != len(thetas):
        raise ValueError(f"starts must be (Q, S) or (P={len(thetas)}, Q, S), got {starts.shape}")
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
    ``(P, Q, n_samples)``. The same ``rng`` state gives the same rollouts.
    """
    if isinstance(n_samples, bool) or not isinstance(n_samples, (int, np.integer)) or n_samples < 1:
        raise ValueError(f"n_samples must be an integer >= 1, got {n_samples!r}")
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 0:
        raise ValueError(f"steps must be an integer >= 0, got {steps!r}")
    thetas, starts = _as_batch(domain, thetas, starts)
    P, Q, S = starts.shape
    N = int(n_samples)
    R = Q * N  # rollouts per policy
    A, F = domain.theta_shape
    n = P * R
    # Internal layout is action-/feature-major per policy, (P, A, R) and (P, F, R), so that every
    # elementwise pass runs over R contiguous rollouts (see core.policy on short axes).
    s = np.repeat(starts, N, axis=1).reshape(n, S)
    states = np.empty((n, steps + 1, S))
    actions = np.empty((n, steps), dtype=np.int64)
    # A state row viewed as one opaque S×8-byte item: NumPy then copies and selects whole rows
    # instead of running its inner loop over S = 2..5 numbers (≈4× faster for the freeze/store).
    row = np.dtype((np.void, 8 * S))
    states_rows = states.view(row)[..., 0]  # (n, K+1)
    states[:, 0] = s
    live = ~domain.terminal(s)
    all_live = bool(live.all())
    z = np.empty((P, A, R))
    phi_t = np.empty((P, F, R))
    if with_score:
        # Σ_b (1[a=b] − π_b) = 0 row by row, so the last action's score is minus the sum of the
        # others': only A − 1 blocks are accumulated.
        acc = np.zeros((P, A - 1, F, R))
        tmp = np.empty((P, F, R))
    for k in range(steps):
        phi = domain.features(s)  # (n, F)
        np.copyto(phi_t, phi.reshape(P, R, F).transpose(0, 2, 1))
        np.matmul(thetas, phi_t, out=z)
        p = softmax(z, axis=1, out=z)  # (P, A, R)
        a = sample_actions(p, rng, axis=1).reshape(n)
        if with_score:
            w = np.negative(p[:, : A - 1], out=p[:, : A - 1])  # −π_b for b < A−1 (p is spent)
            a_pr = a.reshape(P, R)
            for b in range(A - 1):
                w[:, b] += a_pr == b
            if not all_live:
                w *= live.reshape(P, 1, R)
            for b in range(A - 1):
                np.multiply(w[:, b, None, :], phi_t, out=tmp)
                acc[:, b] += tmp
        s_next = np.ascontiguousarray(domain.step(s, a, rng), dtype=np.float64)
        if all_live:
            s = s_next
            actions[:, k] = a
        else:
            # absorbing: terminal rows keep their state and record action -1
            s = (
                np.where(live, s_next.view(row)[:, 0], s.view(row)[:, 0])
                .view(np.float64)
                .reshape(n, S)
            )
            actions[:, k] = np.where(live, a, -1)
        states_rows[:, k + 1] = s.view(row)[:, 0]
        if all_live:
            live = ~domain.terminal(s)
            all_live = bool(live.all())
        else:
            live &= ~domain.terminal(s)
    out_states = states.reshape(P, Q, N, steps + 1, S)
    out_actions = actions.reshape(P, Q, N, steps)
    score = None
    if with_score:
        score = np.empty((P, R, A, F))
        score[:, :, : A - 1] = acc.transpose(0, 3, 1, 2)
        score[:, :, A - 1] = -acc.sum(axis=1).transpose(0, 2, 1)
        score = score.reshape(P, Q, N, A, F)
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

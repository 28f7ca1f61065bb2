"""The one place that rolls out softmax policies in a domain.

Everything that simulates a policy goes through here: the likelihood's rollouts, the query
selectors, the automated expert, evaluation of returns and the replays of learned policies.
All systems are stepped together as one batch; the only Python loop is over time steps.

A terminal state is absorbing: it is frozen, its later actions are recorded as ``-1`` (whose
action vector is taken as zero by :func:`core.likelihood.dissimilarity`) and they contribute no
score.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from core.domains.base import Domain, check_states
from core.policy import check_theta, live_steps, sample_actions, softmax

__all__ = ["Rollouts", "rollout", "episode_returns", "episode_totals", "trajectory_returns"]

#: float64 items (256 KiB) per block of the score's product buffer: fits in L2
_CHUNK_ITEMS = 32768


@dataclass(frozen=True)
class Rollouts:
    """A batch of K-step trajectories with batch shape ``B = (P, Q, N)``.

    - ``states``: ``(*B, K+1, S)`` float64, s_0 .. s_K
    - ``actions``: ``(*B, K)`` int64, a_0 .. a_{K-1}; ``-1`` once the system is terminal. A
      continuous domain's (:attr:`Domain.action_box`): ``(*B, K, U)`` float64, the Gaussian
      draws (the environment was given them clipped to the Box), NaN once terminal
    - ``score``: ``(*B, A, F)`` float64, Σ_k ∇_θ log π(a_k|s_k,θ) over live steps, or ``None``;
      a strided view of an ``(P, A, F, Q·N)`` block (use ``np.ascontiguousarray`` if that matters)
    """

    states: np.ndarray
    actions: np.ndarray
    score: np.ndarray | None = None

    @property
    def alive(self) -> np.ndarray:
        """``(*B, K)`` bool: step k was taken from a live state."""
        return live_steps(self.actions)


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


def _check_count(value: object, what: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{what} must be an integer >= {minimum}, got {value!r}")
    return int(value)


class _Stepper:
    """The per-step work shared by :func:`rollout` and :func:`episode_returns`.

    ``P`` policies, each driving ``R`` systems stored policy-major in ``(n = P R, S)`` states.
    Internally the action and feature axes come first per policy, ``(P, A, R)`` and
    ``(P, F, R)``, so that every elementwise pass runs over R contiguous systems (see
    :mod:`core.policy` on short axes). Buffers are reused from step to step.
    """

    def __init__(self, domain: Domain, thetas: np.ndarray, R: int, starts: np.ndarray,
                 uniform: np.ndarray | None = None) -> None:
        self.domain, self.thetas, self.R = domain, thetas, R
        self.box = domain.action_box
        #: systems whose actions are uniform over the Box (a continuous domain's uniform-random
        #: baseline, which no Gaussian θ is), ``(n,)`` bool, or ``None``
        self.uniform = None
        if uniform is not None and self.box is not None and np.any(uniform):
            self.uniform = np.repeat(np.asarray(uniform, dtype=bool), R)
        #: steps this batch (``domain`` itself unless it keeps its systems in objects)
        self.sim = domain.simulator(starts)
        self.P = len(thetas)
        self.A, self.F = domain.theta_shape
        self.z = np.empty((self.P, self.A, R))
        self._phi_t = np.empty((self.P, self.F, R))
        #: φ of the last :meth:`act` as ``(P, F, R)``
        self.phi_t = self._phi_t
        # A state row viewed as one opaque item of S float64: NumPy then selects and copies
        # whole rows instead of running its inner loop over S = 2..5 numbers (about 4x faster).
        self.row = np.dtype((np.void, 8 * domain.state_dim))

    def act(self, s: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Actions ``(n,)`` drawn at states ``s (n, S)`` and their probabilities ``(P, A, R)``;
        for a continuous domain, Gaussian draws ``(n, U)`` and their means ``(P, U, R)``.

        The probabilities (means) live in a reused buffer: valid until the next call.
        """
        P, F, R = self.P, self.F, self.R
        phi = self.domain.features(s)  # (n, F)
        if phi.T.flags.c_contiguous:  # built feature-major: (P, F, R) is a free view
            self.phi_t = phi.T.reshape(F, P, R).transpose(1, 0, 2)
        else:
            self.phi_t = self._phi_t
            np.copyto(self.phi_t, phi.reshape(P, R, F).transpose(0, 2, 1))
        np.matmul(self.thetas, self.phi_t, out=self.z)
        if self.box is not None:  # a = θ φ + σ ε, one normal per system and dimension
            return self.box.sample(self.z.transpose(0, 2, 1), rng, self.uniform), self.z
        p = softmax(self.z, axis=1, out=self.z)
        return sample_actions(p, rng, axis=1).reshape(P * R), p

    def rows(self, s: np.ndarray) -> np.ndarray:
        """``(n, S)`` float64 -> ``(n,)`` view of whole rows."""
        return s.view(self.row)[:, 0]

    def freeze(self, dead: np.ndarray, s_next: np.ndarray, s: np.ndarray) -> np.ndarray:
        """``s_next`` with the ``dead`` rows (absorbing terminal states) of ``s``: ``(n, S)``.

        Writes into ``s_next``, the fresh array :meth:`step` returned.
        """
        np.copyto(self.rows(s_next), self.rows(s), where=dead)
        return s_next

    def step(self, s: np.ndarray, a: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self.box is not None:  # the environment is given the draws clipped to its Box
            a = self.box.clip(a)
        s_next = self.sim.step(s, a, rng)
        return np.ascontiguousarray(s_next, dtype=np.float64)


def rollout(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    n_samples: int,
    steps: int,
    rng: np.random.Generator,
    *,
    with_score: bool = False,
    live_only: bool = False,
    uniform: np.ndarray | None = None,
) -> Rollouts:
    """Roll out every policy from every start state ``n_samples`` times for ``steps`` steps.

    ``thetas``: ``(P, A, F)`` (or one ``(A, F)``, P = 1); ``starts``: ``(Q, S)`` shared by all
    policies or ``(P, Q, S)`` one set per policy. Returns :class:`Rollouts` with batch shape
    ``(P, Q, n_samples)``. The same ``rng`` state gives the same rollouts: each step draws one
    uniform per system (policy-major order), then calls ``domain.step`` with ``rng``.

    ``live_only``: once a quarter of the systems have reached a terminal state, step only the
    live ones (the same distribution of rollouts, about twice as fast where most policies fail
    early, as on Bicycle; but fewer random numbers are drawn, so the rollouts differ from the
    default's for the same ``rng``). Not with ``with_score``. ``uniform``: as in
    :func:`episode_returns`.
    """
    if live_only and with_score:
        raise ValueError("live_only rollouts carry no score")
    N = _check_count(n_samples, "n_samples", 1)
    K = _check_count(steps, "steps", 0)
    thetas, starts = _as_batch(domain, thetas, starts)
    P, Q, S = starts.shape
    R = Q * N  # systems per policy
    n = P * R
    A, F = domain.theta_shape
    s = np.repeat(starts, N, axis=1).reshape(n, S)
    run = _Stepper(domain, thetas, R, s, uniform)
    # a batch held in objects steps all its rows together
    live_only = live_only and run.sim is domain
    # written time-major, one contiguous (n, S) block per step, and transposed once at the end:
    # a Bicycle likelihood call took 0.49-0.50 s so against 0.53 s writing each step's n rows
    # K + 1 rows apart
    steps_states = np.empty((K + 1, n, S))
    # −1 until a step is taken: the steps of only the live systems leave the others' as they are
    box = domain.action_box
    actions = (np.full((n, K), -1, dtype=np.int64) if box is None
               else np.full((n, K, A), np.nan))
    steps_states[0] = s
    live = ~domain.terminal(s)
    all_live = bool(live.all())
    if with_score:
        # Σ_b (1[a=b] − π_b) = 0 row by row, so the last action's score is minus the sum of the
        # others': only blocks b < A − 1 of acc (P, A, F, R) are accumulated step by step.
        acc = np.zeros((P, A, F, R))
        # the product φ ⊙ w goes through a cache-sized buffer, a block of policies at a time
        chunk = max(1, min(P, _CHUNK_ITEMS // max(1, F * R)))
        tmp = np.empty((chunk, F, R))
    for k in range(K):
        if live_only and not all_live and 4 * np.count_nonzero(live) < 3 * n:
            _step_live(domain, run, thetas, s, live, actions[:, k], rng)
            steps_states[k + 1] = s
            continue
        a, p = run.act(s, rng)
        if with_score and box is not None:
            # ∇_θ log N(a; θφ, σ²) = ((a − θφ) / σ²) φᵀ, accumulated as (P, U, F, R)
            w = (a.reshape(P, R, A).transpose(0, 2, 1) - p) / (box.sd * box.sd)[:, None]
            if not all_live:
                w *= live.reshape(P, 1, R)
            acc += w[:, :, None, :] * run.phi_t[:, None]
        elif with_score:
            w = np.negative(p[:, : A - 1], out=p[:, : A - 1])  # −π_b for b < A−1 (p is spent)
            a_pr = a.reshape(P, R)
            for b in range(A - 1):
                w[:, b] += a_pr == b
            if not all_live:
                w *= live.reshape(P, 1, R)  # absorbed systems contribute no score
            for lo in range(0, P, chunk):
                hi = min(P, lo + chunk)
                t = tmp[: hi - lo]
                for b in range(A - 1):
                    np.multiply(w[lo:hi, b, None, :], run.phi_t[lo:hi], out=t)
                    acc[lo:hi, b] += t
        s_next = run.step(s, a, rng)
        if all_live:
            s = s_next
            actions[:, k] = a
        else:
            dead = ~live
            s = run.freeze(dead, s_next, s)
            # a is spent: the step has been taken
            np.copyto(a, -1 if box is None else np.nan,
                      where=dead if box is None else dead[:, None])
            actions[:, k] = a
        steps_states[k + 1] = s
        if all_live:
            live = ~domain.terminal(s)
            all_live = bool(live.all())
        else:
            live &= ~domain.terminal(s)
    score = None
    if with_score:
        if box is None:
            last = acc[:, A - 1]
            for b in range(A - 1):
                last -= acc[:, b]
        # a strided view, not a copy: a fresh 8·P·R·A·F-byte result costs its page faults on
        # every call (about 15% of a Mountain Car batch of 10⁴ rollouts)
        score = acc.transpose(0, 3, 1, 2).reshape(P, Q, N, A, F)
    states = _system_major(steps_states, run.row)
    return Rollouts(states.reshape(P, Q, N, K + 1, S),
                    actions.reshape(P, Q, N, K, *actions.shape[2:]), score)


def _system_major(steps_states: np.ndarray, row: np.dtype) -> np.ndarray:
    """``(T, n, S)`` -> a C-contiguous ``(n, T, S)`` copy, moved as whole ``row`` items (one
    state each) and a block of systems at a time, so that the block's rows of every step stay
    in cache while they are written out."""
    T, n, S = steps_states.shape
    out = np.empty((n, T, S))
    src, dst = steps_states.view(row)[..., 0], out.view(row)[..., 0]  # (T, n), (n, T)
    block = 64
    for lo in range(0, n, block):
        dst[lo : lo + block] = src[:, lo : lo + block].T
    return out


def _step_live(domain: Domain, run: _Stepper, thetas: np.ndarray, s: np.ndarray,
               live: np.ndarray, actions: np.ndarray, rng: np.random.Generator) -> None:
    """One step of the ``live`` systems only, in place: states ``s (n, S)``, ``live (n,)``,
    and this step's ``actions (n,)``, whose other entries are left as they are (``-1``)."""
    idx = np.flatnonzero(live)
    if not len(idx):
        return
    s_live = s[idx]
    z = np.einsum("nf,naf->na", domain.features(s_live), thetas[idx // run.R])
    if run.box is not None:
        a = run.box.sample(z, rng, None if run.uniform is None else run.uniform[idx])
    else:
        a = sample_actions(softmax(z, axis=1, out=z), rng, axis=1)
    s_next = run.step(s_live, a, rng)
    s[idx] = s_next
    actions[idx] = a
    live[idx] = ~domain.terminal(s_next)


def episode_returns(
    domain: Domain,
    thetas: np.ndarray,
    n_episodes: int,
    rng: np.random.Generator,
    *,
    horizon: int | None = None,
    uniform: np.ndarray | None = None,
) -> np.ndarray:
    """Undiscounted return of ``n_episodes`` episodes from P0 per policy.

    ``thetas``: ``(P, A, F)`` or ``(A, F)`` -> ``(P, n_episodes)`` float64. For the
    uniform-random policy pass zeros (softmax), and on a continuous domain also mark its row in
    ``uniform (P,)`` bool: those rows act uniformly over the Box, whatever their θ. Episodes run for ``horizon`` (default ``domain.T``)
    steps; steps spent in an absorbing state earn ``domain.terminal_reward``. States are not
    stored, so long horizons cost no memory. Random numbers are drawn as in :func:`rollout`
    (after the ``P · n_episodes`` start states), so both replay the same episodes for a seed.
    """

    def reward(s: np.ndarray, a: np.ndarray, s_next: np.ndarray, live: np.ndarray | None
               ) -> np.ndarray:
        if live is None:
            return domain.reward(s, s_next)
        return np.where(live, domain.reward(s, s_next), domain.terminal_reward(s))

    return episode_totals(domain, thetas, n_episodes, rng, reward, horizon=horizon,
                          uniform=uniform)


#: what :func:`episode_totals` adds up: ``(s (n, S), a (n,), s_next (n, S), live (n,) bool or
#: None when every system is live) -> (n,)`` or ``(n, G)``
PerStep = Callable[[np.ndarray, np.ndarray, np.ndarray, "np.ndarray | None"], np.ndarray]


def episode_totals(
    domain: Domain,
    thetas: np.ndarray,
    n_episodes: int,
    rng: np.random.Generator,
    per_step: PerStep,
    *,
    horizon: int | None = None,
    uniform: np.ndarray | None = None,
) -> np.ndarray:
    """The sum over ``horizon`` (default ``domain.T``) steps of ``per_step(s, a, s', live)``
    along ``n_episodes`` episodes from P0 per policy ``thetas (P, A, F)`` (or ``(A, F)``) ->
    ``(P, n_episodes, ...)``, with ``per_step``'s trailing shape. A step spent absorbed is
    passed with ``live`` False, its action ``-1`` (NaN on a continuous domain) and ``s'``
    meaningless (only ``s``, its frozen state, may be read). The episodes, their random numbers
    and their order, and ``uniform``, are :func:`episode_returns`'."""
    n_episodes = _check_count(n_episodes, "n_episodes", 1)
    T = _check_count(domain.T if horizon is None else horizon, "horizon", 1)
    thetas = check_theta(thetas, domain.theta_shape, "thetas")
    if thetas.ndim == 2:
        thetas = thetas[None]
    if thetas.ndim != 3:
        raise ValueError(f"thetas must be (P, A, F) or (A, F), got {thetas.shape}")
    P = len(thetas)
    s = np.ascontiguousarray(domain.sample_start(P * n_episodes, rng), dtype=np.float64)
    run = _Stepper(domain, thetas, n_episodes, s, uniform)
    live = ~domain.terminal(s)
    total = None
    for _ in range(T):
        a, _ = run.act(s, rng)
        s_next = run.step(s, a, rng)
        if live.all():
            step = per_step(s, a, s_next, None)
            s = s_next
        else:
            gone = (np.where(live, a, -1) if run.box is None
                    else np.where(live[:, None], a, np.nan))
            step = per_step(s, gone, s_next, live)
            s = run.freeze(~live, s_next, s)
        total = step if total is None else total + step
        live &= ~domain.terminal(s)
    assert total is not None  # T ≥ 1 steps were taken
    return total.reshape(P, n_episodes, *total.shape[1:])


def trajectory_returns(domain: Domain, states: np.ndarray, actions: np.ndarray) -> np.ndarray:
    """Undiscounted return of stored trajectories, with :func:`episode_returns`' accounting: a
    step from a live state earns ``domain.reward(s_k, s_{k+1})``, a step spent absorbed (action
    ``-1``) earns ``domain.terminal_reward(s_k)``.

    ``states (..., K+1, S)``, ``actions (..., K)`` (continuous: ``(..., K, U)``) -> ``(...)``
    float64.
    """
    states = np.asarray(states, dtype=np.float64)
    taken = live_steps(actions)  # (..., K)
    K, S = taken.shape[-1], states.shape[-1]
    if states.shape[:-2] != taken.shape[:-1] or states.shape[-2] != K + 1:
        raise ValueError(f"states (..., K+1, S) and actions (..., K) disagree: {states.shape}, "
                         f"{np.shape(actions)}")
    s = states[..., :-1, :].reshape(-1, S)
    s_next = states[..., 1:, :].reshape(-1, S)
    r = np.where(taken.reshape(-1), domain.reward(s, s_next), domain.terminal_reward(s))
    return r.reshape(taken.shape).sum(axis=-1)

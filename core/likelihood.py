"""The one place that computes the expert response model and the likelihood of answers.

Notation (docs/model.md, "The response model"): a query is (s_0, ξ_A, ξ_B); y = 1 means A
preferred. The dissimilarity of two K-step trajectories is

    f(ξ, ξ') = Σ_{t=0..K} ‖(s_t − s'_t) / scale‖ + Σ_{t=0..K−1} ‖u(a_t) − u(a'_t)‖,

with u the action's real vector (zero for the ``-1`` recorded once a system is terminal). On a
continuous domain u(a) is the action the environment was given, clip(a) to the Box, divided by
the Box's range (zero for the NaN recorded once terminal).
d(ξ, θ) = E f(ξ, ξ*), ξ* ~ π_θ from ξ's start; f* = d(ξ_B, θ) − d(ξ_A, θ) and
P(y = 1 | q, θ) = Φ(f*/σ_r). An answer "equal" enters as y = ½, i.e. half an observation of
each preference, so it pulls the posterior towards policies for which the two runs look alike.

A second response model, the **surprise** model (``LearnerConfig.surprise_response``; beyond the
paper), replaces d by d(ξ, θ) = −Σ_t log π(a_t|s_t, θ), how surprising ξ's own actions are under
π_θ: P(y = 1) = Φ((L_A − L_B)/c) with L the runs' summed action log-probabilities. It is the
regret model of human preference (Knox et al. 2022) with the optimal advantage taken as
α log π*, the maximum-entropy identity on which Contrastive Preference Learning rests (Hejna et
al. 2024): the person prefers the run whose actions a good policy would rather take, not the one
that ends up nearer the target's runs. It needs no rollouts and is exact
(:func:`action_surprise`; :func:`response_dissimilarity` chooses between the two). c is then in
nats, not in units of f.

Two estimators of d live here:

- :func:`expected_dissimilarity` / :func:`dissimilarity_gradient`: plain Monte Carlo over
  rollouts of θ itself (for the selectors, the automated expert and the reference tests). The
  gradient is the score-function estimator ∇d = E[f ∇ log P(ξ*|θ)] (no minus sign: docs/model.md,
  "Slip 1: the sign of the gradient") with a leave-one-out baseline.
- :class:`ISLikelihood`: the surrogate the posterior sampler uses. Rollouts are drawn once from a
  mixture of reference policies θ_1..θ_R (the previous posterior's samples) and reweighted to
  any θ by self-normalised importance sampling with the balance-heuristic weight
  w(ξ) = P(ξ|θ) / (1/R Σ_r P(ξ|θ_r)). The state-transition densities cancel (they do not depend
  on θ), so only action probabilities enter. With the rollouts fixed, the surrogate log posterior
  is a smooth deterministic function of θ, so HMC with exact gradients samples it soundly: the
  noise of the estimate is frozen for the whole sampling run instead of changing between the
  leapfrog steps and the accept test. Its gradient, Σ_n w̃_n (f_n − d̂) ∇ log P(ξ_n|θ), carries
  the self-normalised baseline d̂ automatically.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from scipy.special import log_ndtr, ndtr

from core.domains.base import Domain
from core.policy import BoxActions, check_theta, gaussian_log_density, live_steps, log_probs
from core.rollout import Rollouts, rollout
from core.vocabulary import CHOICES

__all__ = [
    "CHOICE_VALUES",
    "choice_targets",
    "dissimilarity",
    "response_probability",
    "log_prior",
    "probit_log_likelihood",
    "expected_dissimilarity",
    "rollout_dissimilarities",
    "difference_estimates",
    "action_surprise",
    "response_dissimilarity",
    "monte_carlo_log_likelihood",
    "dissimilarity_gradient",
    "ISLikelihood",
]

#: y of each answer; "skip" carries no data
CHOICE_VALUES = {"A": 1.0, "B": 0.0, "equal": 0.5}
assert set(CHOICE_VALUES) | {"skip"} == set(CHOICES)

_LOG_SQRT_2PI = 0.5 * np.log(2.0 * np.pi)


def choice_targets(choices: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Map answers to (indices of answers that carry data, their y values)."""
    keep, ys = [], []
    for i, c in enumerate(choices):
        if c == "skip":
            continue
        if c not in CHOICE_VALUES:
            raise ValueError(f"unknown choice {c!r}; expected one of A, B, equal, skip")
        keep.append(i)
        ys.append(CHOICE_VALUES[c])
    return np.array(keep, dtype=np.int64), np.array(ys, dtype=np.float64)


def _action_distances(domain: Domain) -> np.ndarray | BoxActions:
    """``(A + 1, A + 1)``: ‖u(a) − u(b)‖ for every pair of actions, where index ``-1`` (the
    last) is the zero vector of a terminal system's "no action"; a continuous domain's Box,
    from which :func:`_action_term` computes them."""
    if domain.action_box is not None:
        return domain.action_box
    vals = domain.action_values
    table = np.vstack([vals, np.zeros((1, vals.shape[1]))])
    return np.linalg.norm(table[:, None] - table[None, :], axis=-1)


def dissimilarity(
    domain: Domain,
    states_a: np.ndarray,
    actions_a: np.ndarray,
    states_b: np.ndarray,
    actions_b: np.ndarray,
    scale: np.ndarray | None = None,
) -> np.ndarray:
    """f(ξ_a, ξ_b) for broadcastable batches.

    ``states_*``: ``(..., K+1, S)``; ``actions_*``: ``(..., K)`` int -> ``(...)`` float64.
    ``scale`` defaults to ``domain.state_scale``; pass ``np.ones(S)`` for the paper's raw units.
    """
    scale = domain.state_scale if scale is None else np.asarray(scale, dtype=np.float64)
    return _dissimilarity(states_a, actions_a, states_b, actions_b, scale,
                          _action_distances(domain))


def _action_term(actions_a: np.ndarray, actions_b: np.ndarray,
                 distances: np.ndarray | BoxActions) -> np.ndarray:
    """Σ_t ‖u(a_t) − u(a'_t)‖: discrete ``actions_* (..., K)`` through the table
    ``distances``; continuous ``(..., K, U)`` on the Box ``distances`` -> ``(...)``."""
    if isinstance(distances, BoxActions):
        u_a = np.nan_to_num(distances.clip(actions_a) / distances.scale)  # NaN: terminal, 0
        u_b = np.nan_to_num(distances.clip(actions_b) / distances.scale)
        return np.linalg.norm(u_a - u_b, axis=-1).sum(axis=-1)
    return distances[actions_a, actions_b].sum(axis=-1)


def _dissimilarity(states_a: np.ndarray, actions_a: np.ndarray, states_b: np.ndarray,
                   actions_b: np.ndarray, scale: np.ndarray,
                   distances: np.ndarray | BoxActions) -> np.ndarray:
    """:func:`dissimilarity` with the state ``scale (S,)`` and the action-distance table
    ``distances (A+1, A+1)`` given, for callers that evaluate f many times."""
    # the norm over the short state axis built one state variable at a time: the same
    # operations in the same order per element as np.linalg.norm's reduction, but the
    # temporaries are S times smaller (1.5x faster on a Bicycle query's (P, N, J, K+1, S))
    sq = None
    for i in range(states_a.shape[-1]):
        t = np.subtract(states_a[..., i], states_b[..., i], dtype=np.float64)
        t /= scale[i]
        t *= t
        if sq is None:
            sq = t
        else:
            sq += t
    assert sq is not None  # a state has at least one variable
    ds = np.sqrt(sq, out=sq).sum(axis=-1)
    return ds + _action_term(actions_a, actions_b, distances)


def response_probability(
    d_a: np.ndarray, d_b: np.ndarray, sigma_r: float | np.ndarray, lapse: float = 0.0
) -> np.ndarray:
    """P(y = 1 | q, θ) = λ/2 + (1 − λ) Φ((d_B − d_A) / σ_r), elementwise (λ = ``lapse``;
    ``sigma_r`` one response noise or one per row, broadcast)."""
    return 0.5 * lapse + (1.0 - lapse) * ndtr((np.asarray(d_b) - np.asarray(d_a)) / sigma_r)


def probit_log_likelihood(
    z: np.ndarray, y: np.ndarray, lapse: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Σ over the last axis of y log P(z) + (1 − y) log P(−z), and its derivative in z, with
    P(z) = λ/2 + (1 − λ) Φ(z) (λ = ``lapse``: the share of answers that are guesses; the paper's
    probit is λ = 0).

    ``z``: ``(..., D)``, ``y``: ``(D,)`` -> ``((...), (..., D))``. Stable for large |z|. A lapse
    bounds what one answer can cost, log(λ/2), where the probit's cost grows as z²/2.
    """
    lp, lm = log_ndtr(z), log_ndtr(-z)
    log_pdf = -0.5 * z * z - _LOG_SQRT_2PI
    if lapse > 0.0:
        guess, sure = np.log(0.5 * lapse), np.log1p(-lapse)
        lp, lm = np.logaddexp(guess, sure + lp), np.logaddexp(guess, sure + lm)
        log_pdf = log_pdf + sure
    dz = y * np.exp(log_pdf - lp) - (1.0 - y) * np.exp(log_pdf - lm)
    return (y * lp + (1.0 - y) * lm).sum(axis=-1), dz


def log_prior(
    thetas: np.ndarray, mu: float | np.ndarray, sigma2: float | np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """log N(θ; μ, diag σ²) up to a constant and its gradient: ``(..., P)`` -> ``(...), (..., P)``;
    ``mu`` and ``sigma2`` are scalars or ``(P,)``."""
    diff = thetas - mu
    if np.ndim(sigma2) == 0:  # one variance: divide once (the documented results' arithmetic)
        return -0.5 * (diff * diff).sum(axis=-1) / sigma2, -diff / sigma2
    return -0.5 * (diff * diff / sigma2).sum(axis=-1), -diff / sigma2


def _query_arrays(queries: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    starts = np.stack([q.start for q in queries])
    states = np.stack([q.states for q in queries])  # (D, 2, K+1, S)
    actions = np.stack([q.actions for q in queries])  # (D, 2, K)
    return starts, states, actions


def expected_dissimilarity(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    n_rollouts: int,
    rng: np.random.Generator,
    scale: np.ndarray | None = None,
    live_only: bool = False,
) -> np.ndarray:
    """Monte-Carlo d(ξ, θ) for every policy and every trajectory of every query.

    ``thetas (P, A, F)``, ``starts (Q, S)``, ``states (Q, J, K+1, S)``, ``actions (Q, J, K)``
    (J trajectories per query, all starting at ``starts``) -> ``(P, Q, J)``. One batch of
    ``n_rollouts`` rollouts per policy and query serves all J trajectories. ``live_only`` as
    in :func:`core.rollout.rollout`.
    """
    return rollout_dissimilarities(domain, thetas, starts, states, actions, n_rollouts, rng,
                                   scale, live_only).mean(axis=2)


def rollout_dissimilarities(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    n_rollouts: int,
    rng: np.random.Generator,
    scale: np.ndarray | None = None,
    live_only: bool = False,
) -> np.ndarray:
    """f(ξ, ξ*_n) of every trajectory ξ of every query to each of ``n_rollouts`` fresh rollouts
    ξ*_n of every policy, the terms whose mean over n is :func:`expected_dissimilarity`:
    ``(P, Q, N, J)``, arguments as there."""
    K = states.shape[-2] - 1
    r = rollout(domain, thetas, starts, n_rollouts, K, rng, live_only=live_only)
    P, Q, N, J = len(r.states), len(starts), n_rollouts, states.shape[1]
    f = np.empty((P, Q, N, J))
    scale = domain.state_scale if scale is None else np.asarray(scale, dtype=np.float64)
    distances = _action_distances(domain)
    # one query at a time, (P, N, 1, K+1, S) against (J, K+1, S): the temporaries of a whole
    # batch (P·Q·N·J·(K+1)·S, 126 MB for a Bicycle block) would stream through memory 4 times
    for q in range(Q):
        f[:, q] = _dissimilarity(r.states[:, q, :, None], r.actions[:, q, :, None], states[q],
                                 actions[q], scale, distances)
    return f


def action_surprise(
    domain: Domain, thetas: np.ndarray, states: np.ndarray, actions: np.ndarray
) -> np.ndarray:
    """The surprise model's d(ξ, θ) = −Σ_t log π(a_t|s_t, θ) of every trajectory's own actions
    under every policy: ``thetas (P, A, F)``, ``states (Q, J, K+1, S)``, ``actions (Q, J, K)``
    -> ``(P, Q, J)``.

    A step after a terminal state (action ``-1``) adds log A: the run is still K steps long,
    spent in an absorbing state where no action changes anything, and there a maximum-entropy
    policy is uniform. (Adding nothing instead would make every run that ends early look
    likelier, a fall as much as a goal; the learner is not told which an end is.)

    A continuous domain's ``actions (Q, J, K, U)``: log π is the Gaussian density of the drawn
    action, and a step after a terminal state adds the log volume of the Box (the uniform
    density there, the maximum-entropy one on a Box)."""
    thetas = check_theta(thetas, domain.theta_shape)
    if thetas.ndim != 3:
        raise ValueError(f"thetas must be a batch (P, A, F), got shape {thetas.shape}")
    box = domain.action_box
    if box is not None:
        Q, J, K, U = actions.shape
        taken_u = actions.reshape(-1, U)
        live_u = live_steps(taken_u)
        phi = domain.features(states[..., :K, :].reshape(Q * J * K, -1)[live_u])
        out = np.full((len(thetas), Q * J * K), -float(np.log(box.scale).sum()))
        out[:, live_u] = gaussian_log_density(phi, taken_u[live_u], thetas, box.sd)
        return -out.reshape(len(thetas), Q, J, K).sum(axis=-1)
    Q, J, K = actions.shape
    taken = actions.reshape(-1)
    live = taken >= 0
    phi = domain.features(states[..., :K, :].reshape(Q * J * K, -1)[live])  # (n_live, F)
    picked = np.take_along_axis(log_probs(phi, thetas), taken[live][None, :, None], axis=2)
    out = np.full((len(thetas), Q * J * K), -np.log(domain.theta_shape[0]))
    out[:, live] = picked[..., 0]
    return -out.reshape(len(thetas), Q, J, K).sum(axis=-1)


def response_dissimilarity(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    n_rollouts: int,
    rng: np.random.Generator,
    scale: np.ndarray | None = None,
    live_only: bool = False,
    surprise: bool = False,
) -> np.ndarray:
    """The learner's d(ξ, θ) of every trajectory of every query under every policy,
    ``(P, Q, J)`` as :func:`expected_dissimilarity` (the paper's model, Monte Carlo over
    ``n_rollouts`` rollouts of each θ), or with ``surprise`` :func:`action_surprise` (exact;
    ``starts``, ``n_rollouts``, ``rng``, ``scale`` and ``live_only`` unused)."""
    if surprise:
        return action_surprise(domain, thetas, states, actions)
    return expected_dissimilarity(domain, thetas, starts, states, actions, n_rollouts, rng,
                                  scale, live_only)


def monte_carlo_log_likelihood(
    domain: Domain,
    thetas: np.ndarray,
    queries: Sequence,
    y: np.ndarray,
    n_rollouts: int,
    sigma_r: float | np.ndarray,
    rng: np.random.Generator,
    scale: np.ndarray | None = None,
    lapse: float = 0.0,
    live_only: bool = False,
    surprise: bool = False,
    noise_aware: bool = False,
) -> np.ndarray:
    """log P(D|θ) with d from ``n_rollouts`` fresh rollouts of each θ itself (plain Monte Carlo,
    no importance weights): ``thetas (P, A, F)``, D ``queries`` with ``y (D,)`` -> ``(P,)``.
    ``sigma_r``: one response noise, or each policy's own ``(P,)``. ``lapse`` as in
    :func:`probit_log_likelihood`, ``live_only`` as in :func:`core.rollout.rollout`; with
    ``surprise`` the surprise model's exact d instead (:func:`response_dissimilarity`).

    ``noise_aware`` (the paper's model only, ``n_rollouts`` >= 2): each answer's probability
    is Φ(f̂*/sqrt(c² + v̂)) instead of the plug-in Φ(f̂*/c), with v̂ the variance of the
    Monte-Carlo f̂* estimated from the same rollouts (:func:`difference_estimates`): the
    probability of the answer averaged over what the exact f* may be given the rollouts
    (f* ~ N(f̂*, v̂)), so a policy is not judged on a noisy f̂* as if it were exact
    (docs/learner.md, "Is the posterior calibrated?")."""
    starts, states, actions = _query_arrays(queries)
    if noise_aware and not surprise:
        f_hat, v_hat = difference_estimates(domain, thetas, starts, states, actions, n_rollouts,
                                            rng, scale, live_only)
        c = _per_policy(sigma_r)
        return probit_log_likelihood(f_hat / np.sqrt(c * c + v_hat), y, lapse)[0]
    d = response_dissimilarity(domain, thetas, starts, states, actions, n_rollouts, rng, scale,
                               live_only, surprise)
    return probit_log_likelihood((d[..., 1] - d[..., 0]) / _per_policy(sigma_r), y, lapse)[0]


def difference_estimates(
    domain: Domain,
    thetas: np.ndarray,
    starts: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    n_rollouts: int,
    rng: np.random.Generator,
    scale: np.ndarray | None = None,
    live_only: bool = False,
) -> tuple[np.ndarray, np.ndarray]:
    """The Monte-Carlo f̂* = d̂(ξ_B, θ) − d̂(ξ_A, θ) of every query under every policy and the
    variance of that estimate, ``(P, Q)`` each, for ``states (Q, 2, K+1, S)`` (the other
    arguments as in :func:`expected_dissimilarity`; ``n_rollouts`` >= 2).

    f̂* is exactly the plug-in's (the same rollouts serve both runs of a query); its variance
    is the sample variance over the rollouts n of f(ξ_B, ξ*_n) − f(ξ_A, ξ*_n), divided by
    their number."""
    if n_rollouts < 2:
        raise ValueError("the variance of a Monte-Carlo f* needs n_rollouts >= 2")
    f = rollout_dissimilarities(domain, thetas, starts, states, actions, n_rollouts, rng,
                                scale, live_only)
    d = f.mean(axis=2)
    return d[..., 1] - d[..., 0], (f[..., 1] - f[..., 0]).var(axis=2, ddof=1) / n_rollouts


def _per_policy(sigma_r: float | np.ndarray) -> float | np.ndarray:
    """A scalar as it is, each policy's ``(P,)`` as ``(P, 1)`` against ``(P, D)``."""
    return sigma_r if np.ndim(sigma_r) == 0 else np.asarray(sigma_r)[:, None]


def dissimilarity_gradient(
    domain: Domain,
    theta: np.ndarray,
    start: np.ndarray,
    states: np.ndarray,
    actions: np.ndarray,
    n_rollouts: int,
    rng: np.random.Generator,
    *,
    baseline: bool = True,
    scale: np.ndarray | None = None,
) -> tuple[float, np.ndarray]:
    """Score-function estimate of d(ξ, θ) and ∇_θ d(ξ, θ) for one trajectory ξ.

    ``theta (A, F)``, ``start (S,)``, ``states (K+1, S)``, ``actions (K,)`` -> ``(d, (A, F))``.
    With ``baseline`` each rollout's f is centred on the mean f of the OTHER N−1 rollouts, which
    keeps the estimator unbiased (the baseline is independent of that rollout's score).
    """
    if baseline and n_rollouts < 2:
        raise ValueError("a leave-one-out baseline needs n_rollouts >= 2")
    K = states.shape[0] - 1
    r: Rollouts = rollout(domain, theta, start[None], n_rollouts, K, rng, with_score=True)
    f = dissimilarity(domain, r.states[0, 0], r.actions[0, 0], states, actions, scale)  # (N,)
    assert r.score is not None  # with_score=True
    score = r.score[0, 0]  # (N, A, F)
    d = float(f.mean())
    if baseline:
        f = f - (f.sum() - f) / (n_rollouts - 1)
    return d, (f[:, None, None] * score).mean(axis=0)


class ISLikelihood:
    """Self-normalised importance-sampling surrogate of the log likelihood of D (see module doc).

    Built once per posterior resample from the answered queries and R reference policies; then
    :meth:`__call__` evaluates log P(D|θ) and its gradient for a batch of C policies at once.
    """

    def __init__(
        self,
        domain: Domain,
        queries: Sequence,
        y: np.ndarray,
        references: np.ndarray,
        n_per_reference: int,
        sigma_r: float,
        rng: np.random.Generator,
        scale: np.ndarray | None = None,
        lapse: float = 0.0,
    ) -> None:
        """``queries``: D objects with ``start (S,)``, ``states (2, K+1, S)``, ``actions (2, K)``;
        ``y (D,)`` in [0, 1]; ``references (R, A, F)``."""
        refs = check_theta(references, domain.theta_shape, "references")
        self.domain, self.sigma_r, self.lapse = domain, float(sigma_r), float(lapse)
        self.y = np.asarray(y, dtype=np.float64)
        self.D = len(queries)
        if self.D != len(self.y):
            raise ValueError(f"{self.D} queries but {len(self.y)} answers")
        self.A, self.F = domain.theta_shape
        if self.D == 0:
            return
        starts, states, actions = _query_arrays(queries)
        K = states.shape[-2] - 1
        R = len(refs)
        r = rollout(domain, refs, starts, n_per_reference, K, rng)  # batch (R, D, n)
        self.N = R * n_per_reference
        # (D, N, ...) with rollout n = (reference, sample)
        roll_states = np.swapaxes(r.states, 0, 1).reshape(self.D, self.N, K + 1, -1)
        roll_actions = np.swapaxes(r.actions, 0, 1).reshape(self.D, self.N, K,
                                                            *r.actions.shape[4:])  # [, U]
        f = dissimilarity(
            domain, roll_states[:, :, None], roll_actions[:, :, None],
            states[:, None], actions[:, None], scale,
        )  # (D, N, 2)
        self.f_a, self.f_b = f[..., 0], f[..., 1]
        self.K = K
        self.box = domain.action_box
        if self.box is not None:
            self._gaussian_statistics(roll_states, roll_actions, refs)
            return
        # Steps are laid out time-major, step (k, n) at k·DN + n, padded to K per rollout: a sum
        # over each rollout's steps is then a sum of K contiguous rows and a per-rollout factor
        # broadcasts over them (no gather or reduceat per step). A padded step (after a
        # terminal state) has φ = 0, so it adds nothing to the gradient and log A to the
        # log-normaliser, which is taken off again.
        DN = self.D * self.N
        act = np.moveaxis(roll_actions, -1, 0).reshape(K, DN)
        live = act >= 0
        phi = domain.features(np.moveaxis(roll_states[:, :, :K], 2, 0).reshape(K * DN, -1))
        phi[~live.reshape(-1)] = 0.0  # (K·DN, F)
        self._live_steps = int(live.sum())
        # float32's log A, as the padded steps add it
        self._padding_log_norm = (K - live.sum(axis=0)) * float(np.log(np.float32(self.A)))
        # Σ over each rollout's steps of onehot(a_k) ⊗ φ(s_k), (DN, A·F): the rollout's summed
        # logits of the actions it took are θ · this, and the "taken" half of the score
        # Σ_k (onehot(a_k) − π_k) ⊗ φ_k is this too, so neither needs a per-step pass.
        cell = (np.arange(DN) * self.A + act)[live]
        live_phi = phi[live.reshape(-1)]
        self.phi_taken = np.stack(
            [np.bincount(cell, weights=live_phi[:, j], minlength=DN * self.A)
             for j in range(self.F)], axis=1).reshape(DN, self.A * self.F)
        self.phi_sum = phi.reshape(K, DN, self.F).sum(axis=0)  # (DN, F): Σ_k φ(s_k)
        self.phi32 = phi.astype(np.float32)
        self.phi_t = np.ascontiguousarray(self.phi32.T)  # (F, K·DN)
        # |(θ_b − θ_0) · φ_k| ≤ ‖θ_b − θ_0‖ · max_k ‖φ_k‖, the bound that decides the shift
        self._phi_norm = float(np.linalg.norm(phi, axis=1).max())
        # log of the balance-heuristic proposal density of each rollout's actions
        logp_refs = self._log_path_probs(refs, with_pi=False)[0]  # (R, D*N)
        m = logp_refs.max(axis=0)
        self.log_q = m + np.log(np.exp(logp_refs - m).mean(axis=0))

    def _gaussian_statistics(self, roll_states: np.ndarray, roll_actions: np.ndarray,
                             refs: np.ndarray) -> None:
        """A continuous domain's rollouts ``(D, N, K+1, S)``, ``(D, N, K, U)`` as the sufficient
        statistics of their Gaussian path densities. Up to a constant that does not depend on
        θ (and cancels in the self-normalised weights),

            log P(ξ_n|θ) = Σ_u (θ_u · b_nu − ½ θ_uᵀ G_n θ_u) / σ_u²,
            b_nu = Σ_k a_kuφ_k,  G_n = Σ_k φ_k φ_kᵀ  (live steps k),

        so the surrogate is exact and its cost does not grow with K."""
        assert self.box is not None  # a continuous domain's
        DN = self.D * self.N
        acts = roll_actions.reshape(DN * self.K, -1)
        live = live_steps(acts)
        self._live_steps = int(live.sum())
        phi = self.domain.features(roll_states[:, :, : self.K].reshape(DN * self.K, -1))
        phi[~live] = 0.0
        acts = np.where(live[:, None], acts, 0.0)
        phi = phi.reshape(DN, self.K, self.F)
        self.b = np.einsum("nku,nkf->nuf", acts.reshape(DN, self.K, -1), phi)  # (DN, U, F)
        self.G = np.einsum("nkf,nkg->nfg", phi, phi)  # (DN, F, F)
        self.inv_var = 1.0 / (self.box.sd * self.box.sd)  # (U,)
        logp_refs = self._log_path_probs(refs, with_pi=False)[0]  # (R, D*N)
        m = logp_refs.max(axis=0)
        self.log_q = m + np.log(np.exp(logp_refs - m).mean(axis=0))

    def _gaussian_log_path(self, thetas: np.ndarray) -> np.ndarray:
        """:meth:`_gaussian_statistics`' log P(ξ_n|θ): ``(C, U, F)`` -> ``(C, D·N)``."""
        C = len(thetas)
        lin = (thetas * self.inv_var[:, None]).reshape(C, -1) @ self.b.reshape(len(self.b), -1).T
        quad = np.einsum("cuf,nfg,cug,u->cn", thetas, self.G, thetas, self.inv_var,
                         optimize=True)
        return lin - 0.5 * quad

    @property
    def n_steps(self) -> int:
        """Live steps held by the surrogate (its cost per evaluation is
        O(K · D · N · C · (A − 1) · F), padded steps included)."""
        return 0 if self.D == 0 else self._live_steps

    def _log_path_probs(
        self, thetas: np.ndarray, with_pi: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Σ_k log π(a_k|s_k,θ) per rollout: ``(C, A, F)`` -> ``(C, D·N)``, and π_b of the
        actions b ≥ 1 at the time-major padded steps, ``(C, A−1, K·D·N)`` (``None`` unless
        ``with_pi``; π_0 = 1 − Σ_b π_b).

        Logits are taken relative to action 0's: with e_bk = exp((θ_b − θ_0) · φ_k),
        Σ_k log π(a_k|s_k) = θ · phi_taken − θ_0 · phi_sum − Σ_k log(1 + Σ_{b≥1} e_bk). The
        first two terms are exact float64 products per rollout; only the A − 1 exponentials per
        step are float32 (exp is ~4× faster there), laid out so that each pass runs over long
        contiguous rows (numpy reduces a short last axis slowly), and summed per rollout in
        float64, so each step of the energy HMC tests carries only float32 rounding of its
        log-normaliser (a relative 6e-8). The exponents are shifted by their maximum (or 0)
        only when a bound says float32's exp could overflow.
        """
        if self.box is not None:
            return self._gaussian_log_path(thetas), None
        C, A = len(thetas), self.A
        delta = thetas[:, 1:] - thetas[:, :1]  # (C, A−1, F)
        e = (delta.reshape(-1, self.F).astype(np.float32) @ self.phi_t).reshape(C, A - 1, -1)
        shift = None
        if A > 1 and np.linalg.norm(delta, axis=2).max() * self._phi_norm > 60.0:
            shift = np.maximum(e.max(axis=1), 0.0)  # (C, K·DN)
            e -= shift[:, None]
            tot = np.exp(-shift)  # action 0's share
        else:
            tot = np.ones((C, e.shape[2]), dtype=np.float32)
        np.exp(e, out=e)
        for b in range(A - 1):
            tot += e[:, b]
        log_norm = np.log(tot)
        if shift is not None:
            log_norm += shift
        if with_pi:
            e /= tot[:, None]  # now π_b, b ≥ 1
        DN = self.D * self.N
        out = thetas.reshape(C, -1) @ self.phi_taken.T - thetas[:, 0] @ self.phi_sum.T  # (C, DN)
        out -= log_norm.reshape(C, self.K, DN).sum(axis=1, dtype=np.float64)
        out += self._padding_log_norm
        return out, (e if with_pi else None)

    def _weights(
        self, thetas: np.ndarray, with_pi: bool = True
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """Self-normalised importance weights ``(C, D, N)`` and π_b of the actions b ≥ 1,
        ``(C, A−1, K·D·N)`` (or ``None``)."""
        logp, pi = self._log_path_probs(thetas, with_pi)
        logw = (logp - self.log_q).reshape(len(thetas), self.D, self.N)
        logw -= logw.max(axis=-1, keepdims=True)
        w = np.exp(logw)
        w /= w.sum(axis=-1, keepdims=True)
        return w, pi

    def expected_dissimilarities(self, thetas: np.ndarray) -> np.ndarray:
        """The surrogate's d(ξ_A, θ), d(ξ_B, θ) for every query: ``(C, A, F)`` -> ``(C, D, 2)``."""
        w, _ = self._weights(thetas, with_pi=False)
        return np.stack([(w * self.f_a).sum(axis=-1), (w * self.f_b).sum(axis=-1)], axis=-1)

    def log_likelihood(self, thetas: np.ndarray) -> np.ndarray:
        """log P(D|θ) alone, without the gradient's cost: ``(C, A, F)`` -> ``(C,)``."""
        if self.D == 0:
            return np.zeros(len(thetas))
        d = self.expected_dissimilarities(thetas)
        return probit_log_likelihood((d[..., 1] - d[..., 0]) / self.sigma_r, self.y,
                                     self.lapse)[0]

    def __call__(self, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """log P(D|θ) and its gradient: ``thetas (C, A, F)`` -> ``(C,), (C, A, F)``."""
        C = len(thetas)
        if self.D == 0:
            return np.zeros(C), np.zeros((C, self.A, self.F))
        w, pi = self._weights(thetas, with_pi=self.box is None)
        d_a = (w * self.f_a).sum(axis=-1)
        d_b = (w * self.f_b).sum(axis=-1)
        z = (d_b - d_a) / self.sigma_r
        ll, dz = probit_log_likelihood(z, self.y, self.lapse)
        # ∂f*/∂ log P(ξ_n|θ) = w̃_n [(f_Bn − d_B) − (f_An − d_A)]
        c = (dz / self.sigma_r)[..., None] * w * (
            (self.f_b - d_b[..., None]) - (self.f_a - d_a[..., None])
        )
        c = c.reshape(C, -1)
        if self.box is not None:  # Σ_n c_n (b_nu − G_n θ_u) / σ_u²
            cb = (c @ self.b.reshape(len(self.b), -1)).reshape(C, self.A, self.F)
            cG = (c @ self.G.reshape(len(self.G), -1)).reshape(C, self.F, self.F)
            return ll, (cb - np.einsum("cfg,cug->cuf", cG, thetas)) * self.inv_var[:, None]
        # Σ_n c_n Σ_k (onehot(a_k) − π_k) ⊗ φ_k: the onehot half per rollout; π's half per step
        # for b ≥ 1, and for b = 0 from π_0 = 1 − Σ_b π_b
        assert pi is not None  # a softmax's π
        A, F = self.A, self.F
        pi.reshape(C, A - 1, self.K, -1)[...] *= c.astype(np.float32)[:, None, None, :]
        expect = np.empty((C, A, F))
        expect[:, 1:] = (pi.reshape(C * (A - 1), -1) @ self.phi32).reshape(C, A - 1, F)
        expect[:, 0] = c @ self.phi_sum - expect[:, 1:].sum(axis=1)
        return ll, (c @ self.phi_taken).reshape(C, A, F) - expect

    def importance_ess(self, thetas: np.ndarray) -> np.ndarray:
        """Kish effective sample size of the weights per query: ``(C, A, F)`` -> ``(C, D)``."""
        w, _ = self._weights(thetas, with_pi=False)
        return 1.0 / (w * w).sum(axis=-1)

"""The outcome response model: a person who prefers the run that does better by what they see.

The paper's model (:mod:`core.likelihood`) assumes a person who compares each run with what
their own target policy would do from the same start. A person at the page may instead prefer
the run that visibly does better over the steps shown (Christiano et al. 2017; Knox et al. 2022
call this the partial-return model). Here that person has a hidden reward, linear in a basis of
what one can see,

    r_w(s, a, s') = w · ψ(s, a, s'),   ψ = (the domain's ``reward_basis``, absorbed),

where ``absorbed`` is 1 for a step spent in a terminal state (a goal reached, a fall), so the
model learns how much the person values an end. A run's partial return per step is
Ψ(ξ) = (1/K) Σ_{t<K} ψ(s_t, a_t, s_{t+1}), and

    P(y = A | q, w) = λ/2 + (1 − λ) Φ(w · (Ψ(ξ_A) − Ψ(ξ_B))),

the probit link and lapse λ of the paper's robust likelihood. The response noise is 1: only
w/c enters the likelihood, so the prior's scale of w, w ~ N(0, σ_w² I), is the noise scale.
"equal" is y = ½ and "skip" carries no data, as in the paper's model.

The posterior over w is sampled by sequential Monte Carlo over the answers, one answer at a
time, with the exact likelihood (no rollouts: Ψ of a stored run is a sum): reweight by the new
answer, resample, and rejuvenate with random-walk Metropolis moves scaled by the particles'
covariance. The same pass estimates the model's evidence, log P(answers | outcome model) =
Σ_j log mean_i P(y_j | q_j, w_i) over the particles before answer j, which
:mod:`core.mixture` compares with the paper model's.

A person who looks past the steps shown judges each run by where it is heading: their answer
compares the run's whole episode, the K steps shown and then the run's own policy (the query's
θ_A or θ_B) continued from its last state to T steps in all. For them the contrast is the same
linear form with the episode's mean basis per step in place of the shown steps',

    Ψ_ahead(ξ) = (K Ψ(ξ) + (T − K) E[mean ψ of the continuation]) / T,

estimated with ``config.ahead_rollouts`` continuations per run, once per answered query (the
estimates are carried with the particles, :attr:`RewardPosterior.ahead_contrasts`). Whether a
person looks ahead is a latent of the model: each particle carries h ∈ {shown, ahead}, a priori
P(ahead) = ``config.outcome_ahead_prior``, its likelihood is that of its own form, and the
rejuvenation proposes flipping h beside the moves of w; so the posterior share of particles
that look ahead is the probability that this person does, and the evidence is that of the
model with both forms.

What the person wants is then the softmax policy that maximises the expected return of r_w over
whole episodes (:mod:`core.planning`); this module holds the reward side.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from scipy.special import logsumexp, ndtr

from core.domains.base import Domain
from core.hmc import regularised_covariance
from core.likelihood import choice_targets, probit_log_likelihood
from core.model import LearnerConfig, Query, RewardPosterior
from core.rollout import rollout

__all__ = ["ABSORBED", "basis_names", "step_basis", "run_basis", "query_contrasts",
           "outcome_probability", "outcome_log_likelihood", "RewardPosterior", "reward_prior",
           "update_rewards", "reweight_rewards", "sequential_update", "measure_contrast_scale",
           "OutcomePerson", "ahead_basis", "ahead_query_contrasts", "ahead_pair_contrasts",
           "measure_ahead_units",
           "TARGET_ACCEPTANCE"]

#: the name of the basis term every domain gets: 1 for a step spent absorbed
ABSORBED = "absorbed"
#: the random walk's scale is adapted towards this acceptance
TARGET_ACCEPTANCE = 0.3


def basis_names(domain: Domain) -> tuple[str, ...]:
    """The names of ψ's terms, G of them: the domain's reward basis and :data:`ABSORBED`.
    Raises ``ValueError`` for a domain that declares no reward basis."""
    if not domain.reward_basis_names:
        raise ValueError(f"the domain {domain.name!r} declares no reward basis "
                         "(Domain.reward_basis_names), which the outcome response model needs")
    return (*domain.reward_basis_names, ABSORBED)


def step_basis(domain: Domain, states: np.ndarray, actions: np.ndarray,
               next_states: np.ndarray, *, scaled: bool = True) -> np.ndarray:
    """ψ of steps ``states (n, S)``, ``actions (n,)`` (``-1`` for a step spent absorbed),
    ``next_states (n, S)`` -> ``(n, G)``, each term divided by ``domain.reward_basis_scale``
    (with ``scaled``; the model's units: every w, prior and plan is in them).

    A live step is the domain's basis of the state reached, 0 on :data:`ABSORBED`. A step spent
    absorbed is the basis of the frozen state it is spent in (its ``next_states`` row is not
    read) and 1 on :data:`ABSORBED`: a fall counts as a step at the fall's angle and then some,
    a goal as a step at the goal and then some. (With zeros there instead, every term that is
    positive while a run lives would stand in for "did not end", and a learner told that the
    person dislikes falls would learn that they like the cart far out, the pole leaning.)"""
    G = len(basis_names(domain))
    out = np.empty((len(states), G))
    live = np.asarray(actions) >= 0
    reached = np.where(live[:, None], next_states, states)
    out[:, : G - 1] = domain.reward_basis(states, actions, reached)
    out[:, G - 1] = ~live
    if scaled:
        out /= domain.reward_basis_scale
    return out


def run_basis(domain: Domain, states: np.ndarray, actions: np.ndarray, *,
              scaled: bool = True) -> np.ndarray:
    """Ψ(ξ) = (1/K) Σ_t ψ(s_t, a_t, s_{t+1}) of stored runs: ``states (..., K+1, S)``,
    ``actions (..., K)`` -> ``(..., G)``."""
    states = np.asarray(states, dtype=np.float64)
    actions = np.asarray(actions)
    K, S = actions.shape[-1], states.shape[-1]
    psi = step_basis(domain, states[..., :-1, :].reshape(-1, S), actions.reshape(-1),
                     states[..., 1:, :].reshape(-1, S), scaled=scaled)
    return psi.reshape(*actions.shape, -1).mean(axis=-2) if K else \
        np.zeros((*actions.shape[:-1], psi.shape[-1]))


def measure_contrast_scale(domain: Domain, n_queries: int = 256, seed: int = 0) -> np.ndarray:
    """The typical size of each term of Ψ(ξ_A) − Ψ(ξ_B) in unscaled units over ``n_queries``
    queries like the Random selector's (a start from P̂0, two policies from the paper's
    prior, one run each; a fixed seed) -> ``(G,)``: a robust standard deviation, the 75th
    percentile of |Ψ(ξ_A) − Ψ(ξ_B)| / 1.15 (a normal's; the plain one is ruled by the few
    queries where one run ends), the plain one for a term that is mostly 0 (an end seldom
    reached in K steps), 1 for a term that never varies (an end a domain does not have)."""
    rng = np.random.default_rng(seed)
    starts = domain.sample_query_start(n_queries, rng)
    thetas = LearnerConfig().sample_prior(domain, 2 * n_queries, rng)
    r = rollout(domain, thetas, np.repeat(starts, 2, axis=0)[:, None], 1, domain.K, rng)
    psi = run_basis(domain, r.states[:, 0, 0], r.actions[:, 0, 0], scaled=False)
    return _robust_scale(psi[0::2] - psi[1::2])


def query_contrasts(domain: Domain, queries: Sequence[Query]) -> np.ndarray:
    """Ψ(ξ_A) − Ψ(ξ_B) of every query -> ``(D, G)``."""
    if not len(queries):
        return np.zeros((0, len(basis_names(domain))))
    psi = run_basis(domain, np.stack([q.states for q in queries]),
                    np.stack([q.actions for q in queries]))  # (D, 2, G)
    return psi[:, 0] - psi[:, 1]


def ahead_basis(domain: Domain, thetas: np.ndarray, states: np.ndarray, actions: np.ndarray,
                n_rollouts: int, rng: np.random.Generator, horizon: int = 0) -> np.ndarray:
    """Ψ_ahead of runs ``states (n, K+1, S)``, ``actions (n, K)`` of policies ``thetas (n, A,
    F)``, each continued from its last state ``n_rollouts`` times to T steps in all (``horizon``
    steps where set: the planner's, on Bicycle 1,000 of 30,000) -> ``(n, G)`` (module doc; a run
    of K ≥ T steps is its own Ψ)."""
    states = np.asarray(states, dtype=np.float64)
    n, K = len(actions), actions.shape[-1]
    shown = run_basis(domain, states, actions)
    T = min(horizon or domain.T, domain.T)
    rest = T - K
    if rest <= 0 or not n:
        return shown
    if domain.stateful:
        raise ValueError(f"the outcome model's looking-ahead form continues runs from their "
                         f"last state, which {domain.name} cannot be started from")
    r = rollout(domain, thetas, states[:, -1][:, None], n_rollouts, rest, rng)
    later = run_basis(domain, r.states[:, 0], r.actions[:, 0]).mean(axis=1)  # (n, G)
    return (K * shown + rest * later) / T


def ahead_query_contrasts(domain: Domain, queries: Sequence[Query], n_rollouts: int,
                          rng: np.random.Generator, horizon: int = 0,
                          units: np.ndarray | None = None) -> np.ndarray:
    """Ψ_ahead(ξ_A) − Ψ_ahead(ξ_B) of every query, all continuations in one batch -> ``(D,
    G)``; ``units`` as :func:`ahead_pair_contrasts`."""
    if not len(queries):
        return np.zeros((0, len(basis_names(domain))))
    return ahead_pair_contrasts(domain, np.stack([q.thetas for q in queries]),
                                np.stack([q.states for q in queries]),
                                np.stack([q.actions for q in queries]), n_rollouts, rng,
                                horizon, units)


def ahead_pair_contrasts(domain: Domain, thetas: np.ndarray, states: np.ndarray,
                         actions: np.ndarray, n_rollouts: int,
                         rng: np.random.Generator, horizon: int = 0,
                         units: np.ndarray | None = None) -> np.ndarray:
    """Looking-ahead contrasts of pairs ``thetas (D, 2, A, F)``, ``states (D, 2, K+1, S)``,
    ``actions (D, 2, K)`` -> ``(D, G)``: in the shown form's units, or divided by ``units
    (G,)`` (a posterior's ``ahead_units``, the form's own)."""
    D = len(thetas)
    psi = ahead_basis(domain, thetas.reshape(2 * D, *thetas.shape[2:]),
                      states.reshape(2 * D, *states.shape[2:]),
                      actions.reshape(2 * D, *actions.shape[2:]), n_rollouts, rng, horizon)
    psi = psi.reshape(D, 2, -1)
    delta = psi[:, 0] - psi[:, 1]
    return delta if units is None else delta / units


def _robust_scale(delta: np.ndarray) -> np.ndarray:
    """A robust standard deviation of each column of ``delta (n, G)`` (the 75th percentile of
    |delta| / 1.15, a normal's), the plain one for a column that is mostly 0, 1 for a column
    that never varies -> ``(G,)``."""
    robust = np.quantile(np.abs(delta), 0.75, axis=0) / 1.1503
    sd = delta.std(axis=0)
    return np.where(robust > 1e-9, robust, np.where(sd > 1e-9, sd, 1.0))


def measure_ahead_units(domain: Domain, n_rollouts: int, n_queries: int = 128,
                        seed: int = 0, horizon: int = 0) -> np.ndarray:
    """The typical size of each term of a looking-ahead contrast in the shown form's units,
    over ``n_queries`` Random-style queries (as :func:`measure_contrast_scale`; a fixed seed, so
    a domain's units are the same in every session) -> ``(G,)``. Over a whole episode the
    terms weigh differently than over K steps: on Cart-Pole the frozen state of a fall rules
    the position terms, while two falls a few steps apart differ in ``absorbed`` by a few
    hundredths; in the shown form's units no w within the prior could say "the later fall"."""
    rng = np.random.default_rng(seed)
    starts = domain.sample_query_start(n_queries, rng)
    thetas = LearnerConfig().sample_prior(domain, 2 * n_queries, rng)
    r = rollout(domain, thetas, np.repeat(starts, 2, axis=0)[:, None], 1, domain.K, rng)
    A, F = domain.theta_shape
    delta = ahead_pair_contrasts(domain, thetas.reshape(n_queries, 2, A, F),
                                 r.states[:, 0, 0].reshape(n_queries, 2, *r.states.shape[-2:]),
                                 r.actions[:, 0, 0].reshape(n_queries, 2, -1), n_rollouts, rng,
                                 horizon)
    return _robust_scale(delta)


def outcome_probability(weights: np.ndarray, contrasts: np.ndarray,
                        lapse: float = 0.0) -> np.ndarray:
    """P(y = A | q, w) = λ/2 + (1 − λ) Φ(w · ΔΨ) of every draw ``weights (P, G)`` for every
    query's ``contrasts (M, G)`` -> ``(P, M)``."""
    return 0.5 * lapse + (1.0 - lapse) * ndtr(weights @ contrasts.T)


def outcome_log_likelihood(weights: np.ndarray, contrasts: np.ndarray, y: np.ndarray,
                           lapse: float = 0.0) -> np.ndarray:
    """log P(answers | w) of every draw ``weights (P, G)`` for answers with ``contrasts
    (D, G)`` and targets ``y (D,)`` (1 for A, 0 for B, ½ for equal) -> ``(P,)``."""
    if not len(y):
        return np.zeros(len(weights))
    return probit_log_likelihood(weights @ contrasts.T, y, lapse)[0]


@dataclass(frozen=True)
class OutcomePerson:
    """An automated person of the outcome model itself: with reward weights ``weights (G,)`` (in
    the model's scaled units) they answer y ~ P(y | q, w) with the learner's ``lapse``
    (what simulation-based calibration draws the answers from); ``answer`` as
    :meth:`core.expert.AutomatedExpert.answer`."""

    domain: Domain
    config: LearnerConfig
    weights: np.ndarray

    def answer(self, query: Query, rng: np.random.Generator) -> str:
        p = outcome_probability(np.asarray(self.weights)[None], query_contrasts(
            self.domain, [query]), self.config.lapse)[0, 0]
        return "A" if rng.random() < p else "B"


def reward_prior(domain: Domain, config: LearnerConfig,
                 rng: np.random.Generator) -> RewardPosterior:
    """``config.outcome_particles`` draws of w from its prior N(0, σ_w² I), before any answer,
    each with its form h drawn from Bernoulli(``outcome_ahead_prior``) (all myopic at 0)."""
    G = len(basis_names(domain))
    w = config.outcome_prior_sd * rng.standard_normal((config.outcome_particles, G))
    if config.outcome_ahead_prior <= 0.0:
        return RewardPosterior(weights=w, log_evidence=0.0, n_answers=0,
                               step_size=2.38 / np.sqrt(G))
    return RewardPosterior(weights=w, log_evidence=0.0, n_answers=0,
                           step_size=2.38 / np.sqrt(G),
                           ahead=rng.random(config.outcome_particles) < config.outcome_ahead_prior,
                           ahead_units=measure_ahead_units(domain, config.ahead_rollouts,
                                                           horizon=config.plan_horizon),
                           ahead_contrasts=np.zeros((0, G)))


def _ahead_contrasts(domain: Domain, config: LearnerConfig, queries: Sequence[Query],
                     previous: RewardPosterior, rng: np.random.Generator) -> np.ndarray | None:
    """The looking-ahead contrasts ``(D, G)`` of ``queries`` in ``previous.ahead_units``:
    ``previous``' rows for the first ones, continuations estimated for the rest; None for a
    myopic-only model."""
    if previous.ahead is None or previous.ahead_units is None:
        return None
    known = previous.ahead_contrasts
    known = np.zeros((0, len(previous.ahead_units))) if known is None else known[: len(queries)]
    fresh = ahead_query_contrasts(domain, queries[len(known):], config.ahead_rollouts, rng,
                                  config.plan_horizon, previous.ahead_units)
    return np.vstack([known, fresh])


def update_rewards(domain: Domain, config: LearnerConfig, queries: Sequence[Query],
                   choices: Sequence[str], previous: RewardPosterior,
                   rng: np.random.Generator) -> RewardPosterior:
    """The posterior over w after every answer in ``choices`` (aligned with ``queries``),
    continued from ``previous`` (the particles after its ``n_answers`` first answers); its plans
    are carried over unchanged (:func:`core.planning.plan` replans)."""
    keep, y = choice_targets(choices)
    shown = [queries[i] for i in keep]
    contrasts = query_contrasts(domain, shown)
    n_old = int(np.searchsorted(keep, previous.n_answers))  # answers that carry data, seen
    ahead = _ahead_contrasts(domain, config, shown, previous, rng)
    return sequential_update(contrasts, y, n_old, previous, config, rng, len(choices),
                             ahead_contrasts=ahead)


def _log_likelihoods(w: np.ndarray, ahead: np.ndarray | None, contrasts: np.ndarray,
                     ahead_contrasts: np.ndarray | None, y: np.ndarray,
                     lapse: float) -> tuple[np.ndarray, np.ndarray | None]:
    """log P(answers | w, h) of every particle under its own form, and under the other form
    (None for a myopic-only model) -> ``(P,)`` each."""
    own = outcome_log_likelihood(w, contrasts, y, lapse)
    if ahead is None or ahead_contrasts is None:
        return own, None
    looking = outcome_log_likelihood(w, ahead_contrasts, y, lapse)
    return np.where(ahead, looking, own), np.where(ahead, own, looking)


def reweight_rewards(domain: Domain, config: LearnerConfig, rewards: RewardPosterior,
                     queries: Sequence[Query], choices: Sequence[str],
                     rng: np.random.Generator) -> tuple[RewardPosterior, float]:
    """``rewards``' particles weighted by the likelihood of answers they have not seen
    (``queries``/``choices``, the answers after ``rewards.n_answers``) and resampled, with no
    moves: the stand-in while a resample runs (as :func:`core.posterior.reweight_posterior` is
    for the paper's model). Returns it and the log evidence of those answers."""
    from core.smc import systematic_resample

    keep, y = choice_targets(choices)
    shown = [queries[i] for i in keep]
    ahead = None if rewards.ahead is None or rewards.ahead_units is None else \
        ahead_query_contrasts(domain, shown, config.ahead_rollouts, rng,
                              config.plan_horizon, rewards.ahead_units)
    logw, _ = _log_likelihoods(rewards.weights, rewards.ahead, query_contrasts(domain, shown),
                               ahead, y, config.lapse)
    log_z = float(logsumexp(logw) - np.log(len(logw)))
    p = np.exp(logw - logw.max())
    p /= p.sum()
    idx = systematic_resample(p, rng)
    return replace(rewards, weights=rewards.weights[idx], n_answers=rewards.n_answers
                   + len(choices), log_evidence=rewards.log_evidence + log_z,
                   weight_ess=float(1.0 / np.sum(p * p)),
                   ahead=None if rewards.ahead is None else rewards.ahead[idx],
                   ahead_contrasts=None if ahead is None or rewards.ahead_contrasts is None
                   else np.vstack([rewards.ahead_contrasts, ahead])), log_z


def sequential_update(contrasts: np.ndarray, y: np.ndarray, n_old: int,
                      previous: RewardPosterior, config: LearnerConfig,
                      rng: np.random.Generator, n_answers: int | None = None, *,
                      ahead_contrasts: np.ndarray | None = None) -> RewardPosterior:
    """SMC over answers ``n_old..D−1`` of ``contrasts (D, G)`` / ``y (D,)`` from ``previous``'s
    particles (the posterior given the first ``n_old``), one answer at a time: reweight by its
    likelihood (adding log mean weight to the evidence), resample systematically, then
    ``config.outcome_moves`` random-walk Metropolis moves on the posterior given answers
    0..j, each followed by a proposal to flip every particle's form h where the model has both
    (``ahead_contrasts (D, G)``, the looking-ahead form's; ``previous.ahead`` the particles'
    forms). ``n_answers``: the count the result records (skips included); default D."""
    from core.smc import systematic_resample  # the one resampler

    w, h = previous.weights, previous.ahead
    if h is not None and ahead_contrasts is None:
        raise ValueError("particles that carry a form h need the looking-ahead contrasts")
    M, G = w.shape
    sd = config.outcome_prior_sd
    q = float(np.clip(config.outcome_ahead_prior, 1e-12, 1 - 1e-12))
    log_prior_ratio = np.log(q) - np.log1p(-q)  # log P(ahead) / P(shown)
    log_z, scale = previous.log_evidence, previous.step_size
    accepted: list[float] = []
    worst_ess = float(M)

    def seen(j: int) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
        return (contrasts[: j + 1], None if ahead_contrasts is None else
                ahead_contrasts[: j + 1], y[: j + 1])

    for j in range(n_old, len(y)):
        c_j, a_j, y_j = seen(j)
        logw, _ = _log_likelihoods(w, h, c_j[j:], None if a_j is None else a_j[j:], y_j[j:],
                                   config.lapse)
        log_z += float(logsumexp(logw) - np.log(M))
        p = np.exp(logw - logw.max())
        p /= p.sum()
        worst_ess = min(worst_ess, float(1.0 / np.sum(p * p)))
        idx = systematic_resample(p, rng)
        w = w[idx]
        h = None if h is None else h[idx]
        ll, ll_other = _log_likelihoods(w, h, c_j, a_j, y_j, config.lapse)
        for _ in range(config.outcome_moves):
            chol = np.linalg.cholesky(regularised_covariance(w))
            proposal = w + scale * rng.standard_normal((M, G)) @ chol.T
            ll_new, other_new = _log_likelihoods(proposal, h, c_j, a_j, y_j, config.lapse)
            log_alpha = ll_new - ll - 0.5 * ((proposal**2).sum(1) - (w**2).sum(1)) / sd**2
            ok = np.log(rng.random(M)) < log_alpha
            w = np.where(ok[:, None], proposal, w)
            ll = np.where(ok, ll_new, ll)
            rate = float(ok.mean())
            accepted.append(rate)
            scale *= float(np.exp(rate - TARGET_ACCEPTANCE))
            if h is not None and ll_other is not None and other_new is not None:
                ll_other = np.where(ok, other_new, ll_other)
                to_ahead = np.where(h, -log_prior_ratio, log_prior_ratio)
                flip = np.log(rng.random(M)) < ll_other - ll + to_ahead
                h = np.where(flip, ~h, h)
                ll, ll_other = np.where(flip, ll_other, ll), np.where(flip, ll, ll_other)
    return RewardPosterior(
        weights=w, log_evidence=log_z, n_answers=len(y) if n_answers is None else n_answers,
        step_size=scale, acceptance=float(np.mean(accepted)) if accepted else float("nan"),
        weight_ess=worst_ess, ahead=h, ahead_units=previous.ahead_units,
        ahead_contrasts=ahead_contrasts,
        **{name: getattr(previous, name) for name in RewardPosterior.PLAN_FIELDS})

"""Query selection: Random, Query by Disagreement (QBD), Expected Belief Change (EBC) and
Bayesian Active Learning by Disagreement (BALD, the mutual information; beyond the paper).

Each selector is a small frozen object with one method ``select(posterior, rng) -> Query``.
Candidates are built for all start states at once (one batched rollout), never one by one.
Each one's entry in :mod:`core.selector_registry` names its class and holds its words, its
settings and its cost; :func:`make_selector` makes a selector from it.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from importlib import import_module

import numpy as np
from scipy.special import ndtri, xlogy

from core.domains.base import Domain
from core.likelihood import dissimilarity, response_dissimilarity, response_probability
from core.model import LearnerConfig, Posterior, Query, RewardPosterior
from core.outcome import ahead_pair_contrasts, outcome_probability, run_basis
from core.policy import probs, sample_actions
from core.rollout import rollout
from core.selector_registry import SELECTOR_NAMES, selector_entry

__all__ = ["SELECTOR_NAMES", "RandomSelector", "QBDSelector", "EBCSelector", "BALDSelector",
           "make_selector", "ebc_scores", "bald_scores", "model_information",
           "action_information", "qbd_choice", "qbd_threshold"]

def qbd_threshold(sigma_r: float, confidence: float = 0.95) -> float:
    """t with Φ(t/σ_r) = ``confidence``: a disagreement the expert would resolve that surely."""
    return float(sigma_r * ndtri(confidence))


def _query(start: np.ndarray, states: np.ndarray, actions: np.ndarray, thetas: np.ndarray) -> Query:
    return Query(start.copy(), states.copy(), actions.copy(), thetas.copy())


def _pool(config: LearnerConfig, posterior: Posterior) -> np.ndarray:
    """The paper model's policies queries are built from, ``(M, A, F)``: the posterior draws,
    or the mode search's elites with ``select_from_search``."""
    if config.select_from_search and posterior.search is not None:
        return posterior.search
    return posterior.samples


#: with both models of the person (:mod:`core.mixture`), each one's policies make at least this
#: share of the candidates' runs, however sure the learner is: a pair that only one model's
#: policies make cannot tell the models apart
MODEL_FLOOR = 0.2
#: the share of the outcome model's candidate runs made by prior draws rather than its plans
EXPLORE = 0.25
#: below this probability a model's draws are left out of P(y | q, D) (their rollouts cost time
#: and move the score by less than the floor's share)
NEGLIGIBLE = 1e-4


def _mixture_pool(domain: Domain, config: LearnerConfig, posterior: Posterior,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The policies of both models, ``(M, A, F)``, and the probability ``(M,)`` with which a
    candidate's run is made by each: the paper model's draws share 1 − p, the outcome model's
    share p (p its probability, each share at least :data:`MODEL_FLOOR` while both models have
    prior mass). The outcome model's are its plans and planner elites, and for
    :data:`EXPLORE` of its share prior draws: the plans seldom do what the person dislikes (a
    fall), and a reward learned only from good runs does not know what ends them."""
    outcome = posterior.outcome
    assert outcome is not None and outcome.plans is not None
    plans = outcome.plans if outcome.population is None else \
        np.concatenate([outcome.plans, outcome.population])
    fresh = config.sample_prior(domain, len(plans), rng)
    mine = np.concatenate([plans, fresh])
    mine_share = np.concatenate([np.full(len(plans), (1.0 - EXPLORE) / len(plans)),
                                 np.full(len(fresh), EXPLORE / len(fresh))])
    if config.outcome_prior >= 1.0:
        return mine, mine_share
    paper = _pool(config, posterior)
    p = float(np.clip(posterior.outcome_probability, MODEL_FLOOR, 1.0 - MODEL_FLOOR))
    share = np.concatenate([np.full(len(paper), (1.0 - p) / len(paper)), p * mine_share])
    return np.concatenate([paper, mine]), share


def _pool_noise(config: LearnerConfig, posterior: Posterior,
                pick: np.ndarray) -> np.ndarray | float:
    """The response noise of the :func:`_pool` draws ``pick``: each draw's own ``(S, 1)`` when
    the learner infers it (the search's elites, which carry none, take the draws' median),
    else the fixed one."""
    if posterior.noise is None or _pool(config, posterior) is not posterior.samples:
        return posterior.typical_noise(config)
    return posterior.noise[pick][:, None]


def _uniform_proposal(domain: Domain, config: LearnerConfig, pool: np.ndarray,
                      rng: np.random.Generator, M: int) -> tuple[np.ndarray, np.ndarray]:
    """The paper's candidates: M start states from P̂0 and M pairs of uniform draws of ``pool``.

    Returns ``starts (M, S)`` and the pairs' indices into ``pool``, ``(M, 2)``.
    """
    starts = domain.sample_query_start(M, rng)
    return starts, rng.integers(len(pool), size=(M, 2))


def _entropy(q: np.ndarray) -> np.ndarray:
    """H(q) = −Σ_a q_a log q_a in nats along the last axis, ``(..., A)`` -> ``(...)``."""
    return -xlogy(q, q).sum(axis=-1)


def action_information(p: np.ndarray) -> np.ndarray:
    """The mutual information between the action and θ at each state, in nats, from the
    action probabilities of each draw, ``(P, n, A)`` -> ``(n,)``: H[E_θ π(·|s,θ)] −
    E_θ H[π(·|s,θ)], large where the draws each act firmly but differently."""
    return _entropy(p.mean(axis=0)) - _entropy(p).mean(axis=0)


def _disagreement_proposal(domain: Domain, config: LearnerConfig, pool: np.ndarray,
                           rng: np.random.Generator, M: int) -> tuple[np.ndarray, np.ndarray]:
    """BALD's candidates: the M of ``bald_screen`` · M starts from P̂0 where the draws of
    ``pool`` disagree most about the first action (:func:`action_information`), and pairs
    whose second policy is drawn in proportion to how differently it acts there from the
    first (total variation), when ``bald_split_pairs``. Only policy evaluations at the
    starts: no rollout. Same returns as :func:`_uniform_proposal`.
    """
    P = len(pool)
    if config.bald_screen > 1:
        screened = domain.sample_query_start(config.bald_screen * M, rng)
        info = action_information(probs(domain.features(screened), pool))  # (L·M,)
        starts = screened[np.argsort(-info, kind="stable")[:M]]
    else:
        starts = domain.sample_query_start(M, rng)
    idx = rng.integers(P, size=(M, 2))
    if not config.bald_split_pairs:
        return starts, idx
    first = idx[:, 0]
    p = probs(domain.features(starts), pool)  # (P, M, A)
    weight = 0.5 * np.abs(p - p[first, np.arange(M)]).sum(axis=-1).T + 1e-12  # (M, P)
    second = sample_actions(weight / weight.sum(axis=1, keepdims=True), rng)  # one per row
    return starts, np.stack([first, second], axis=1)


Proposal = Callable[[Domain, LearnerConfig, np.ndarray, np.random.Generator, int],
                    tuple[np.ndarray, np.ndarray]]


def _candidates(domain: Domain, config: LearnerConfig, posterior: Posterior,
                rng: np.random.Generator, n_rollouts: int, M: int | None = None,
                propose: Proposal = _uniform_proposal):
    """M (default ``config.n_candidates``) start states and pairs of posterior draws from
    ``propose``, and ``n_rollouts`` rollouts of each.

    Returns ``starts (M, S)``, ``thetas (M, 2, A, F)``, rollout states ``(M, 2, N, K+1, S)``
    and actions ``(M, 2, N, K)`` (continuous: ``(M, 2, N, K, U)``).
    """
    M = config.n_candidates if M is None else M
    if posterior.outcome is not None and posterior.outcome.plans is not None:
        pool, share = _mixture_pool(domain, config, posterior, rng)
        starts = domain.sample_query_start(M, rng)
        idx = rng.choice(len(pool), size=(M, 2), p=share)
    else:
        pool = _pool(config, posterior)
        starts, idx = propose(domain, config, pool, rng, M)
    thetas = pool[idx]  # (M, 2, A, F)
    A, F = domain.theta_shape
    # policy (m, j) rolls out from start m only: P = 2M policies, each with its own start
    own_starts = np.repeat(starts, 2, axis=0)[:, None]  # (2M, 1, S)
    r = rollout(domain, thetas.reshape(2 * M, A, F), own_starts, n_rollouts, domain.K, rng)
    S = domain.state_dim
    states = r.states.reshape(M, 2, n_rollouts, domain.K + 1, S)
    actions = r.actions.reshape(M, 2, n_rollouts, domain.K, *r.actions.shape[4:])  # [, U]
    return starts, thetas, states, actions


@dataclass(frozen=True)
class RandomSelector:
    """s_0 ~ P̂0; θ_a, θ_b i.i.d. from the PRIOR; one rollout of each."""

    domain: Domain
    config: LearnerConfig

    def select(self, posterior: Posterior, rng: np.random.Generator) -> Query:
        d, c = self.domain, self.config
        start = d.sample_query_start(1, rng)
        thetas = c.sample_prior(d, 2, rng)
        r = rollout(d, thetas, start, 1, d.K, rng)
        return _query(start[0], r.states[:, 0, 0], r.actions[:, 0, 0], thetas)


def qbd_choice(disagreement: np.ndarray, threshold: float) -> int:
    """Index of the first candidate whose disagreement ``(M,)`` exceeds ``threshold``, else of
    the largest disagreement."""
    passing = np.flatnonzero(disagreement > threshold)
    return int(passing[0]) if len(passing) else int(np.argmax(disagreement))


@dataclass(frozen=True)
class QBDSelector:
    """Query by disagreement: the first of M candidates whose expected f(ξ_i, ξ_j) exceeds t,
    Φ(t/σ_r) = 0.95, else the candidate of largest disagreement. All M are simulated in one
    batch (the paper draws them one by one and stops early; the chosen query is the same)."""

    domain: Domain
    config: LearnerConfig

    def select(self, posterior: Posterior, rng: np.random.Generator) -> Query:
        d, c = self.domain, self.config
        starts, thetas, states, actions = _candidates(d, c, posterior, rng, c.qbd_rollouts)
        g = dissimilarity(d, states[:, 0], actions[:, 0], states[:, 1], actions[:, 1],
                          c.scale(d)).mean(axis=1)  # (M,)
        # t is in units of f; under the surprise model the learner's c is in nats, so the
        # threshold takes the expert's σ_r (QBD's disagreement is a distance either way)
        noise = c.sigma_r if c.surprise_response else posterior.typical_noise(c)
        m = qbd_choice(g, qbd_threshold(noise))
        return _query(starts[m], states[m, :, 0], actions[m, :, 0], thetas[m])


def ebc_scores(p_theta: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Expected belief change H(q) from P(y=1|q,θ_s) of each posterior draw, ``(S, M)`` -> ``(M,)``.

    H(q) = Σ_y P(y|q,D) E_θ|1 − P(y|q,θ)/P(y|q,D)| with P(y|q,D) = E_θ P(y|q,θ) (docs/model.md,
    "Slip 2: EBC's normalising constants"),
    which for a binary answer equals 2 E_θ |P(y=1|q,θ) − P(y=1|q,D)|. ``weights (S,)``: each
    draw's posterior mass (summing to 1; default equal), for draws of two models.
    """
    if weights is None:
        p_bar = p_theta.mean(axis=0)
        return 2.0 * np.abs(p_theta - p_bar).mean(axis=0)
    p_bar = weights @ p_theta
    return 2.0 * (weights @ np.abs(p_theta - p_bar))


def _most_informative(domain: Domain, config: LearnerConfig, posterior: Posterior,
                      rng: np.random.Generator, M: int,
                      score: Callable[..., np.ndarray],
                      propose: Proposal = _uniform_proposal) -> Query:
    """Of M candidate queries (one rollout of each policy of a pair of draws), the one of
    highest ``score(p)``, with ``p (S, M)`` = P(y=1|q,θ_s) for ``ebc_samples`` posterior draws
    θ_s from ``ebc_rollouts`` rollouts of each (with ``surprise_response``, exact from the
    candidates' own actions): every draw on every candidate in one batch. With the outcome
    model (:mod:`core.mixture`) ``p`` also holds ``ebc_samples`` draws of w (exact, from the
    candidates' partial returns), and ``score(p, weights)`` weighs each model's draws by its
    probability."""
    d, c = domain, config
    starts, thetas, states, actions = _candidates(d, c, posterior, rng, 1, M, propose)
    states, actions = states[:, :, 0], actions[:, :, 0]  # (M, 2, K+1, S), (M, 2, K)
    p_outcome = 0.0 if posterior.outcome is None else posterior.outcome_probability
    if c.outcome_prior >= 1.0:
        p_outcome = 1.0
    rows, masses = [], []
    if p_outcome < 1.0 - NEGLIGIBLE:
        pool = _pool(c, posterior)
        pick = rng.choice(len(pool), size=c.ebc_samples, replace=len(pool) < c.ebc_samples)
        dd = response_dissimilarity(d, pool[pick], starts, states, actions, c.ebc_rollouts, rng,
                                    c.scale(d), surprise=c.surprise_response)  # (S, M, 2)
        rows.append(response_probability(dd[..., 0], dd[..., 1],
                                         _pool_noise(c, posterior, pick), c.lapse))  # (S, M)
        masses.append(np.full(c.ebc_samples, (1.0 - p_outcome) / c.ebc_samples))
    if posterior.outcome is not None and p_outcome > NEGLIGIBLE:
        rewards = posterior.outcome
        pick = rng.choice(len(rewards.weights), size=c.ebc_samples,
                          replace=len(rewards.weights) < c.ebc_samples)
        rows.append(_outcome_rows(d, c, rewards, pick, thetas, states, actions, rng))
        masses.append(np.full(c.ebc_samples, p_outcome / c.ebc_samples))
    if len(rows) == 1 and posterior.outcome is None:
        m = int(np.argmax(score(rows[0])))  # the paper's arithmetic, for its results
    else:
        value = score(np.vstack(rows), np.concatenate(masses))
        if c.select_model_weight > 0 and len(rows) == 2:
            value = value + c.select_model_weight * model_information(rows[0], rows[1],
                                                                      p_outcome)
        m = int(np.argmax(value))
    return _query(starts[m], states[m], actions[m], thetas[m])


def model_information(p_target: np.ndarray, p_outcome: np.ndarray,
                      outcome_probability: float) -> np.ndarray:
    """I(y; model | q) in nats: what an answer to each candidate tells about which model the
    person follows, from P(y=1|q, ·) of each model's draws, ``p_target (S, M)`` and
    ``p_outcome (S', M)``, and the outcome model's probability -> ``(M,)``; large where the
    two models predict different answers."""
    q = outcome_probability
    a, b = p_target.mean(axis=0), p_outcome.mean(axis=0)
    return _binary_entropy((1 - q) * a + q * b) - (1 - q) * _binary_entropy(a) \
        - q * _binary_entropy(b)


def _outcome_rows(domain: Domain, config: LearnerConfig, rewards: RewardPosterior,
                  pick: np.ndarray, thetas: np.ndarray, states: np.ndarray,
                  actions: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """P(y = A | q, w_s, h_s) of the outcome particles ``pick`` (S,) on candidates of policies
    ``thetas (M, 2, A, F)`` with runs ``states (M, 2, K+1, S)``, ``actions (M, 2, K)`` -> ``(S,
    M)``: exact from the runs' partial returns for a myopic particle, from the candidates' own
    continuations (:func:`core.outcome.ahead_pair_contrasts`) for one that looks ahead."""
    w = rewards.weights[pick]
    psi = run_basis(domain, states, actions)  # (M, 2, G)
    p = outcome_probability(w, psi[:, 0] - psi[:, 1], config.lapse)
    if rewards.ahead is not None and rewards.ahead_units is not None and rewards.ahead[pick].any():
        ahead = ahead_pair_contrasts(domain, thetas, states, actions, config.ahead_rollouts,
                                     rng, config.plan_horizon, rewards.ahead_units)  # (M, G)
        looking = outcome_probability(w, ahead, config.lapse)
        p = np.where(rewards.ahead[pick][:, None], looking, p)
    return p


@dataclass(frozen=True)
class EBCSelector:
    """Expected belief change: of M candidates (as in QBD, one rollout each), the one whose
    answer is expected to move the posterior most in total variation."""

    domain: Domain
    config: LearnerConfig

    def select(self, posterior: Posterior, rng: np.random.Generator) -> Query:
        return _most_informative(self.domain, self.config, posterior, rng,
                                 self.config.n_candidates, ebc_scores)


def _binary_entropy(p: np.ndarray) -> np.ndarray:
    """H(p) = −p log p − (1 − p) log(1 − p) in nats, elementwise, 0 at p ∈ {0, 1}."""
    p = np.clip(p, 0.0, 1.0)
    return -(xlogy(p, p) + xlogy(1.0 - p, 1.0 - p))


def bald_scores(p_theta: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """The mutual information between the answer y and θ for each candidate, in nats, from
    P(y=1|q,θ_s) of each posterior draw, ``(S, M)`` -> ``(M,)``:

        I(y; θ | q, D) = H[E_θ P(y|q,θ)] − E_θ H[P(y|q,θ)]

    (Houlsby et al. 2011, "BALD"): large where the draws are each confident but disagree, so
    the answer is informative about θ rather than about the expert's noise. ``weights (S,)``
    as in :func:`ebc_scores`; with draws of two models it is the information about the model
    and its parameters together.
    """
    if weights is None:
        return _binary_entropy(p_theta.mean(axis=0)) - _binary_entropy(p_theta).mean(axis=0)
    return _binary_entropy(weights @ p_theta) - weights @ _binary_entropy(p_theta)


@dataclass(frozen=True)
class BALDSelector:
    """Bayesian active learning by disagreement: of ``bald_candidates`` candidates (start
    states and pairs of draws, one rollout each, all simulated in one batch), the one whose
    answer carries the most information about θ (:func:`bald_scores`). With ``bald_screen``
    or ``bald_split_pairs`` the candidates are proposed where the draws disagree
    (:func:`_disagreement_proposal`)."""

    domain: Domain
    config: LearnerConfig

    def __post_init__(self) -> None:
        if self.domain.continuous:
            raise ValueError(f"BALD reads the action probabilities of softmax policies; "
                             f"{self.domain.name} has continuous actions (use ebc, qbd or random)")

    def select(self, posterior: Posterior, rng: np.random.Generator) -> Query:
        return _most_informative(self.domain, self.config, posterior, rng,
                                 self.config.bald_candidates, bald_scores,
                                 _disagreement_proposal)


def make_selector(name: str, domain: Domain, config: LearnerConfig):
    """The selector called ``name``, made from its class in its registry entry
    (:data:`core.selector_registry.SELECTORS`); ``ValueError`` naming the known ones."""
    module, cls = selector_entry(name).cls.split(":")
    return getattr(import_module(module), cls)(domain, config)

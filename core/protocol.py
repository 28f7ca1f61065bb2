"""One learning step of a session, as a pure function: the web service, ``tpq run`` and
``tpq experiment`` all call these, so the same seed gives the same queries, answers and MAP
policies everywhere.

Convention (``n`` = answers so far, skips included; rngs from :func:`core.seeding.session_rng`):

- posterior n: the prior draws for n = 0 (``session_rng(seed, 0, "posterior")``), else
  ``update_posterior`` on all n answers warm-started from posterior n−1
  (``session_rng(seed, n, "posterior")``); the web service may warm-start from an older
  posterior m < n−1 when a person answered several queries while the sampler ran;
- query n (for n < max_queries): ``select_query`` on posterior n (``session_rng(seed, n, "select")``);
  or, when a person answers faster than the sampler, a provisional query n: ``select_query`` on
  an older posterior m reweighted by answers m..n−1 (:func:`provisional_query`; answer j's
  likelihood with ``session_rng(seed, j, "reweight")``, resampling and selection with the same
  ``"select"`` stream);
- the automated expert's answer to query n: ``session_rng(seed, n, "expert")``;
- the MAP policy's estimated return after n answers: ``session_rng(seed, n, "evaluate")``.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Protocol

import numpy as np

from core.domains.base import Domain
from core.learner import (
    LearnerConfig,
    Posterior,
    Query,
    answer_log_likelihood,
    prior_posterior,
    reweight_posterior,
    select_query,
    update_posterior,
)
from core.mixture import reweight_mixture
from core.rollout import episode_returns
from core.seeding import session_rng

__all__ = ["learning_step", "provisional_query", "provisional_posterior", "expert_choice", "evaluate_map",
           "target_and_uniform_returns", "automated_session", "Answerer"]


class Answerer(Protocol):
    """Who answers an automated session: a :class:`core.learner.AutomatedExpert`, or any
    automated person with its ``answer`` (``tpq calibrate``'s, :class:`core.outcome.OutcomePerson`)."""

    def answer(self, query: Query, rng: np.random.Generator) -> str: ...


def learning_step(
    domain: Domain,
    config: LearnerConfig,
    selector: str,
    seed: int,
    queries: Sequence[Query],
    choices: Sequence[str],
    previous: Posterior | None,
    max_queries: int,
) -> tuple[Posterior, Query | None]:
    """Posterior n and query n (``None`` once n == ``max_queries``), n = ``len(choices)``.

    ``previous`` is posterior n−1, or any older posterior to warm-start from (``None`` for
    n = 0); ``queries``/``choices`` are the n answered queries and their answers in order.
    """
    n = len(choices)
    if len(queries) != n or (previous is None) != (n == 0) or n > max_queries:
        raise ValueError(
            f"inconsistent step: {len(queries)} queries, {n} choices, "
            f"previous {'missing' if previous is None else 'given'}, max_queries {max_queries}"
        )
    if n == 0:
        posterior = prior_posterior(domain, config, session_rng(seed, 0, "posterior"))
    else:
        assert previous is not None
        posterior = update_posterior(
            domain, config, queries, choices, previous, session_rng(seed, n, "posterior")
        )
    if n == max_queries:
        return posterior, None
    return posterior, select_query(domain, config, selector, posterior, session_rng(seed, n, "select"))


def provisional_query(
    domain: Domain,
    config: LearnerConfig,
    selector: str,
    seed: int,
    base: Posterior,
    queries: Sequence[Query],
    choices: Sequence[str],
    known: Sequence[np.ndarray] = (),
) -> tuple[Posterior, Query, list[np.ndarray]]:
    """Query n chosen at once from posterior m (``base``) reweighted by the n − m answers since.

    ``queries``/``choices`` are the n − m answered queries after ``base``'s (answer j's
    likelihood uses ``session_rng(seed, j, "reweight")``, so it is the same whichever later
    query needs it). ``known``: log-likelihoods ``(M,)`` of the first answers, returned by an
    earlier call with the same ``base``; they are not computed again. Returns the reweighted
    draws (:func:`provisional_posterior`), the query ``selector`` picks from them
    (``session_rng(seed, n, "select")``, after the reweighting's draws), and the n − m
    log-likelihoods. Milliseconds where :func:`learning_step` takes a sampler run.
    """
    reweighted, rng, log_liks = provisional_posterior(domain, config, seed, base, queries,
                                                      choices, known)
    return reweighted, select_query(domain, config, selector, reweighted, rng), log_liks


def provisional_posterior(
    domain: Domain,
    config: LearnerConfig,
    seed: int,
    base: Posterior,
    queries: Sequence[Query],
    choices: Sequence[str],
    known: Sequence[np.ndarray] = (),
) -> tuple[Posterior, np.random.Generator, list[np.ndarray]]:
    """The posterior a provisional query n is selected from: posterior m (``base``) reweighted
    by the n − m answers since (arguments as in :func:`provisional_query`). Returns it, the
    ``session_rng(seed, n, "select")`` stream after the reweighting's draws (the selection
    continues it) and the n − m log-likelihoods ``(M,)``."""
    m = base.n_answers
    n = m + len(choices)
    if not choices or len(queries) != len(choices) or len(known) > len(choices):
        raise ValueError(
            f"a provisional query needs answers after its base posterior: {len(queries)} queries, "
            f"{len(choices)} choices, {len(known)} known likelihoods"
        )
    paper = config.outcome_prior < 1.0  # only the outcome model learns: no rollouts for θ
    log_liks = list(known) + [
        answer_log_likelihood(domain, config, base.samples, queries[j], choices[j],
                              session_rng(seed, m + j, "reweight"), base.response_noise(config))
        if paper else np.zeros(len(base.samples))
        for j in range(len(known), len(choices))
    ]
    rng = session_rng(seed, n, "select")
    total = np.sum(log_liks, axis=0)
    reweighted = reweight_posterior(base, total, len(choices), rng)
    if base.outcome is not None:
        reweighted = reweight_mixture(domain, config, base, reweighted, total, queries, choices,
                                      rng)
    return reweighted, rng, log_liks


def expert_choice(expert: Answerer, query: Query, seed: int, index: int) -> str:
    """The automated expert's answer to query number ``index`` (one of ``CHOICES``)."""
    return expert.answer(query, session_rng(seed, index, "expert"))


def evaluate_map(
    domain: Domain, config: LearnerConfig, posterior: Posterior, seed: int, n_answers: int
) -> np.ndarray:
    """Returns of ``config.eval_episodes`` episodes of the MAP policy -> ``(eval_episodes,)``."""
    rng = session_rng(seed, n_answers, "evaluate")
    return episode_returns(domain, posterior.map_theta, config.eval_episodes, rng)[0]


def target_and_uniform_returns(
    domain: Domain, n_episodes: int, rng: np.random.Generator
) -> np.ndarray:
    """Returns of the target policy θ* (row 0) and of uniform random (row 1: θ = 0 for softmax
    policies, uniform over the Box for continuous actions) over ``n_episodes`` episodes from P0
    each -> ``(2, n_episodes)``: the two ends of the scale on which a learned policy's return is
    read."""
    thetas = np.stack([domain.target_theta, np.zeros(domain.theta_shape)])
    return episode_returns(domain, thetas, n_episodes, rng, uniform=np.array([False, True]))


def automated_session(
    domain: Domain,
    config: LearnerConfig,
    selector: str,
    seed: int,
    max_queries: int,
    expert: Answerer,
) -> Iterator[tuple[int, Posterior, Query | None, str | None]]:
    """A whole session answered by ``expert``, step by step, in memory.

    Yields ``(n, posterior n, query n, the expert's answer to it)`` for n = 0 .. max_queries;
    the last item has no query and no answer. The same steps, answer for answer, as the web
    service and ``tpq run`` take for this seed.
    """
    queries: list[Query] = []
    choices: list[str] = []
    posterior: Posterior | None = None
    for n in range(max_queries + 1):
        posterior, query = learning_step(domain, config, selector, seed, queries, choices,
                                         posterior, max_queries)
        if query is None:
            yield n, posterior, None, None
            return
        choice = expert_choice(expert, query, seed, n)
        yield n, posterior, query, choice
        queries.append(query)
        choices.append(choice)


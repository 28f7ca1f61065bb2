"""How well the learner predicts a person's next answer before it sees it: the posterior
predictive probability P(y_n = A | q_n, y_0 … y_{n−1}) of each answered query, from the very
posterior the query was selected with, before the answer updates it.

This measure needs no ground truth (no target policy, no task reward): a learner that has
understood what a person wants predicts their next choice, and one that has not is at chance.

P(y = A | q, D) = (1 − p) · E_θ|D[P(y = A | q, θ)] + p · E_w|D[P(y = A | q, w)]

with P(y | q, θ) the paper's likelihood of one answer (:func:`core.posterior.answer_log_likelihood`,
the function the provisional reweighting uses, with answer n's own ``"reweight"`` stream, so it
is the same estimate of P(y_n | q_n, θ_i) that reweighting by answer n multiplies in), the
outcome model's from :func:`core.outcome.reweight_rewards` (its log mean likelihood of the
answer), and p the posterior probability that the person judges by outcomes (0 without that
model, 1 where only it learns). The expectations are over the posterior's equally weighted draws
(HMC's draws, SMC's particles, or a provisional query's reweighted and resampled set), as the
selectors weigh them. With a lapse λ, P(A | q, θ) + P(B | q, θ) = 1, so P(B | q, D) = 1 − P(A).

"Can't tell" (y = ½) and "skip" are not events of that Bernoulli model: they are left out of
the accuracy and the log predictive (:func:`running_scores`).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from core.domains.base import Domain
from core.model import LearnerConfig, Posterior, Query
from core.outcome import reweight_rewards
from core.posterior import answer_log_likelihood
from core.protocol import provisional_posterior
from core.seeding import session_rng

__all__ = ["probability_of_a", "selected_from", "answer_probability", "running_scores",
           "PROBABILITY_FLOOR"]

#: a predictive probability is clipped to [floor, 1 − floor] before its log is taken, so one
#: answer the learner was sure against costs at most log(1e-12) ≈ −27.6 nats
PROBABILITY_FLOOR = 1e-12


def probability_of_a(domain: Domain, config: LearnerConfig, posterior: Posterior, query: Query,
                     seed: int, index: int) -> float:
    """P(y = A | ``query``, the answers ``posterior`` is conditioned on) for query number
    ``index`` of run ``seed`` (module docstring)."""
    p_outcome = 1.0 if config.outcome_prior >= 1.0 else posterior.outcome_probability
    total = 0.0
    if p_outcome < 1.0:
        log_lik = answer_log_likelihood(domain, config, posterior.samples, query, "A",
                                        session_rng(seed, index, "reweight"),
                                        posterior.response_noise(config))  # (M,)
        total += (1.0 - p_outcome) * float(np.mean(np.exp(log_lik)))
    if p_outcome > 0.0 and posterior.outcome is not None:
        _, log_z = reweight_rewards(domain, config, posterior.outcome, [query], ["A"],
                                    session_rng(seed, index, "predictive"))
        total += p_outcome * float(np.exp(log_z))
    return float(np.clip(total, 0.0, 1.0))


def selected_from(domain: Domain, config: LearnerConfig, seed: int, base: Posterior,
                  queries: Sequence[Query], choices: Sequence[str]) -> Posterior:
    """The posterior query n = m + len(choices) was selected from: ``base`` (posterior m)
    itself when no answers came since, else ``base`` reweighted by the answers since
    (``queries``/``choices``, answers m … n−1), exactly as :func:`core.protocol.provisional_query`
    reweighted it (the same streams, the same draws)."""
    if not choices:
        return base
    return provisional_posterior(domain, config, seed, base, queries, choices)[0]


def answer_probability(p_a: float, choice: str) -> float | None:
    """P(the answer given) from P(A): ``p_a`` for "A", 1 − ``p_a`` for "B", ``None`` for
    "equal" and "skip" (not events of the model's Bernoulli answer)."""
    if choice == "A":
        return p_a
    if choice == "B":
        return 1.0 - p_a
    return None


def running_scores(p_a: Sequence[float], choices: Sequence[str]) -> list[tuple[float, float]]:
    """Running predictive accuracy and mean log predictive after each answer, from each
    answer's P(A) ``p_a`` and the answers ``choices`` (same length) -> one ``(accuracy, mean
    log)`` per answer, over the "A"/"B" answers up to it (NaN before the first of them).

    An answer is predicted when its probability exceeds ½ (1), not when below (0), half at
    exactly ½; the log is natural, of the probability clipped at :data:`PROBABILITY_FLOOR`.
    """
    if len(p_a) != len(choices):
        raise ValueError(f"{len(p_a)} probabilities for {len(choices)} answers")
    hits = logs = 0.0
    count = 0
    out = []
    for p, c in zip(p_a, choices, strict=True):
        q = answer_probability(p, c)
        if q is not None:
            hits += 1.0 if q > 0.5 else 0.5 if q == 0.5 else 0.0
            logs += float(np.log(np.clip(q, PROBABILITY_FLOOR, 1.0)))
            count += 1
        out.append((hits / count, logs / count) if count else (float("nan"), float("nan")))
    return out

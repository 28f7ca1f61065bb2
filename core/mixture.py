"""Two models of a person, one learner: which of them is this person, from their own answers.

The paper's model (:mod:`core.smc`) says the person compares each run with what their target
policy would do; the outcome model (:mod:`core.outcome`) says they prefer the run that does
better by a hidden reward of what they see. Both learn from the same answers. Each SMC pass
estimates its model's evidence, log P(answers | model), as the running sum of log mean weights,
so the posterior log odds that this person judges by outcomes is

    log odds = logit(outcome_prior) + log Z_outcome − log Z_target.

The queries are chosen for the mixture (:mod:`core.selectors` weighs each model's draws by its
probability) and the reported policy is the more probable model's (``Posterior.map_theta``):
under 0–1 loss over the two models that is the Bayes choice, and a step-by-step average of two
softmax policies would be a policy neither model recommends.

Where it approximates: the paper model's likelihood is Φ of a Monte-Carlo estimate of d, so its
evidence is that of the smoothed likelihood its engine samples, not of the exact one (the same
approximation its posterior makes); the outcome model's is exact up to SMC's own error (checked
against enumeration in ``tests/core/test_outcome.py``).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import replace

import numpy as np

from core.domains.base import Domain
from core.engine import Engine
from core.model import LearnerConfig, Posterior, Query
from core.outcome import reward_prior, reweight_rewards, update_rewards
from core.planning import plan
from core.smc import smc_init, smc_update

__all__ = ["MAX_LOG_ODDS", "prior_log_odds", "with_outcome_prior", "mixture_init",
           "mixture_update", "MIXTURE", "reweight_mixture"]

#: the log odds stored when one model has all the prior mass (finite, for JSON)
MAX_LOG_ODDS = 700.0


def prior_log_odds(config: LearnerConfig) -> float:
    """logit(``outcome_prior``), clipped to ±:data:`MAX_LOG_ODDS`."""
    p = config.outcome_prior
    if p >= 1.0:
        return MAX_LOG_ODDS
    if p <= 0.0:
        return -MAX_LOG_ODDS
    return float(np.log(p) - np.log1p(-p))


def _log_odds(config: LearnerConfig, log_z_outcome: float, log_z_target: float) -> float:
    if config.outcome_prior >= 1.0:
        return MAX_LOG_ODDS
    return float(np.clip(prior_log_odds(config) + log_z_outcome - log_z_target,
                         -MAX_LOG_ODDS, MAX_LOG_ODDS))


def with_outcome_prior(domain: Domain, config: LearnerConfig, paper: Posterior,
                       rng: np.random.Generator) -> Posterior:
    """``paper`` (the prior draws of θ) with the outcome model's prior draws of w and their
    first plans, before any answer."""
    r_draw, r_plan = rng.spawn(2)
    rewards = plan(domain, config, reward_prior(domain, config, r_draw), r_plan)
    return replace(paper, log_evidence=0.0, outcome=rewards,
                   outcome_log_odds=prior_log_odds(config))


def mixture_init(domain: Domain, config: LearnerConfig, rng: np.random.Generator) -> Posterior:
    """Both models before any answer: the SMC engine's prior draws of θ
    (:func:`core.smc.smc_init`), then the outcome model's of w and their first plans."""
    return with_outcome_prior(domain, config, smc_init(domain, config, rng), rng)


def mixture_update(domain: Domain, config: LearnerConfig, queries: Sequence[Query],
                   choices: Sequence[str], previous: Posterior,
                   rng: np.random.Generator) -> Posterior:
    """Both models after every answer in ``choices``, warm-started from ``previous``: the
    paper's SMC update (skipped when ``outcome_prior`` is 1: θ's draws and state stay
    ``previous``'s), the outcome model's update of w and a new plan, and the posterior log odds
    between them."""
    t0 = time.perf_counter()
    if config.outcome_prior < 1.0:
        paper = smc_update(domain, config, queries, choices, previous, rng)
    else:
        paper = replace(previous, n_answers=len(choices), provenance="sampled",
                        based_on=previous.n_answers)
    r_draw, r_plan = rng.spawn(2)
    base = previous.outcome if previous.outcome is not None else \
        reward_prior(domain, config, r_draw)
    rewards = plan(domain, config, update_rewards(domain, config, queries, choices, base,
                                                  r_draw), r_plan)
    diagnostics = dict(paper.diagnostics)
    if config.outcome_prior >= 1.0:  # only the outcome model learns: its engine's figures
        diagnostics |= {"acceptance": rewards.acceptance, "ess": rewards.weight_ess,
                        "weight_ess": rewards.weight_ess}
    diagnostics["seconds"] = time.perf_counter() - t0
    return replace(paper, diagnostics=diagnostics, outcome=rewards,
                   outcome_log_odds=_log_odds(config, rewards.log_evidence,
                                              paper.log_evidence or 0.0))


#: both models of a person: the SMC engine for θ beside the outcome model's for w
MIXTURE = Engine("mixture", mixture_init, mixture_update)


def reweight_mixture(domain: Domain, config: LearnerConfig, base: Posterior,
                     reweighted: Posterior, paper_log_lik: np.ndarray,
                     queries: Sequence[Query], choices: Sequence[str],
                     rng: np.random.Generator) -> Posterior:
    """The provisional stand-in for both models: ``reweighted`` (``base``'s paper draws
    reweighted by the answers since, whose summed log-likelihoods are ``paper_log_lik (M,)``)
    with ``base``'s outcome particles reweighted by the same answers, and the log odds moved by
    both models' evidence of them. The plans stay ``base``'s."""
    assert base.outcome is not None
    rewards, dz_outcome = reweight_rewards(domain, config, base.outcome, queries, choices, rng)
    dz_target = float(np.max(paper_log_lik) + np.log(np.mean(np.exp(
        paper_log_lik - np.max(paper_log_lik))))) if config.outcome_prior < 1.0 else 0.0
    log_z_target = (base.log_evidence or 0.0) + dz_target
    return replace(reweighted, log_evidence=log_z_target, outcome=rewards,
                   outcome_log_odds=_log_odds(config, rewards.log_evidence, log_z_target))

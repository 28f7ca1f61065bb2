"""The posterior engines' common interface, and the prior every engine starts from.

An engine is a pair of pure functions, in the shape of blackjax's sampling algorithms
(``init`` turns a starting point into a state, ``step`` a state into the next):

- ``init(domain, config, rng) -> Posterior``: the draws before any answer (the prior's), with
  the engine's state to continue from;
- ``update(domain, config, queries, choices, previous, rng) -> Posterior``: the draws after
  every answer in ``choices`` (aligned with ``queries``, all answers so far), warm-started from
  ``previous``, a posterior after its first ``previous.n_answers`` of them.

Each returns one draws type, :class:`core.model.Posterior`: the draws, ``n_answers`` and their
provenance as fields, the engine's own state in ``state`` (a frozen dataclass per engine,
:class:`core.model.HMCEngineState`, :class:`core.model.SMCEngineState`, with ``to_dict`` /
``from_dict``), and in ``diagnostics`` only what a report shows. Randomness comes only from
``rng``, so the same generator gives the same draws.

The engines: :data:`core.posterior.HMC` (the paper's sampler), :data:`core.smc.SMC` and
:data:`core.mixture.MIXTURE` (the SMC engine with the outcome model beside it);
:func:`core.posterior.engine_for` picks one from a :class:`core.model.LearnerConfig`, and
:func:`core.posterior.prior_posterior` / :func:`core.posterior.update_posterior` call it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple, Protocol

import numpy as np

from core.domains.base import Domain
from core.likelihood import log_prior
from core.model import LearnerConfig, Posterior, Query

__all__ = ["Engine", "InitFn", "UpdateFn", "prior_draws", "flat_prior", "prior_density_fn",
           "prior_log_density"]


class InitFn(Protocol):
    """The draws before any answer: ``Posterior`` with ``provenance == "prior"``."""

    def __call__(self, domain: Domain, config: LearnerConfig,
                 rng: np.random.Generator) -> Posterior: ...


class UpdateFn(Protocol):
    """The draws after all ``choices`` (aligned with ``queries``; "skip" carries no data,
    "equal" is y = ½), warm-started from ``previous``: ``provenance == "sampled"``,
    ``n_answers == len(choices)``, ``based_on == previous.n_answers``."""

    def __call__(self, domain: Domain, config: LearnerConfig, queries: Sequence[Query],
                 choices: Sequence[str], previous: Posterior,
                 rng: np.random.Generator) -> Posterior: ...


class Engine(NamedTuple):
    """A posterior engine: its ``name`` and its two functions (see the module's docstring)."""

    name: str
    init: InitFn
    update: UpdateFn


def flat_prior(domain: Domain, config: LearnerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The prior's mean and variance of every weight, flattened ``(A·F,)`` each."""
    mean, sd = config.prior_moments(domain)
    # unscaled, exactly σ²: √2² is not 2 in floating point, and HMC's first mass matrix must
    # stay the prior variance the paper-configuration results were computed with
    var = sd * sd if config.feature_scaling else np.full(sd.shape, config.prior_sigma2)
    return mean.reshape(-1), var.reshape(-1)


def prior_density_fn(
    domain: Domain, config: LearnerConfig
) -> Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """``thetas (C, A, F)`` -> (log prior up to a constant ``(C,)``, its gradient ``(C, A·F)``),
    with the prior's moments computed once (the sampler calls it at every leapfrog step)."""
    mean: np.ndarray | float
    var: np.ndarray | float
    if config.feature_scaling:
        mean, var = flat_prior(domain, config)
    else:  # scalars: the arithmetic of the paper-configuration results
        mean, var = config.prior_mu, config.prior_sigma2

    def fn(thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return log_prior(thetas.reshape(len(thetas), -1), mean, var)

    return fn


def prior_log_density(domain: Domain, config: LearnerConfig,
                      thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """log prior (up to a constant) of ``thetas (C, A, F)`` -> ``(C,)``, and its gradient
    ``(C, A·F)``."""
    return prior_density_fn(domain, config)(thetas)


def prior_draws(domain: Domain, config: LearnerConfig, rng: np.random.Generator
                ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """``config.n_draws`` draws from the prior, what every engine's ``init`` starts from:
    θ ``(M, A, F)``, each one's response noise ``(M,)`` when the learner infers it (else
    ``None``), and their log prior ``(M,)``. Draws θ first, then the noise, from ``rng``."""
    n = config.n_draws
    samples = config.sample_prior(domain, n, rng)
    noise = config.sample_noise(n, rng) if config.infers_noise else None
    lp, _ = prior_log_density(domain, config, samples)
    return samples, noise, lp

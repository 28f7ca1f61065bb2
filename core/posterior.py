"""Sampling the posterior P(θ | D) ∝ N(θ; μ, σ² I) Π_D P(y | q, θ) with HMC.

After each answer the posterior is resampled warm: the chains start where the previous run left
them, with its step size and mass matrix, and the likelihood's rollouts are proposed by a mixture
of the previous posterior's draws (see :class:`core.likelihood.ISLikelihood`).

The sampler moves in rotated coordinates η = H θ, H the orthonormal Helmert basis over actions
whose last row is the mean over actions. A softmax is unchanged when the same vector is added to
every θ_a, so the likelihood is flat along that mean and only the prior bounds it: the posterior
is long in that direction and narrow across it. After the rotation that direction is one axis
per feature; the isotropic prior stays isotropic. From the second resample on, the inverse mass
matrix is the previous posterior's (shrunk) covariance, which undoes the remaining correlations.
``HMCEngineState.chain_positions`` and ``inv_mass`` are in these coordinates.

This module is the HMC engine (:data:`HMC`, ``init`` / ``update`` as :mod:`core.engine`
describes) and the learner's entry points to every engine: :func:`prior_posterior` and
:func:`update_posterior` call the engine :func:`engine_for` picks, and
:func:`reweight_posterior` is the provisional stand-in common to all.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from core.domains.base import Domain
from core.engine import (
    Engine,
    flat_prior,
    prior_density_fn,
    prior_draws,
    prior_log_density,
)
from core.hmc import regularised_covariance, sample
from core.likelihood import ISLikelihood, choice_targets, monte_carlo_log_likelihood
from core.mixture import MIXTURE
from core.model import HMCEngineState, LearnerConfig, Posterior, Query
from core.smc import SMC, systematic_resample

__all__ = ["prior_posterior", "update_posterior", "held_out_log_posterior", "answer_log_likelihood",
           "reweight_posterior", "log_posterior_fn", "helmert_basis", "engine_for", "HMC",
           "hmc_init", "hmc_update", "flat_prior", "prior_density_fn", "prior_log_density"]


def helmert_basis(n: int) -> np.ndarray:
    """Orthonormal ``(n, n)``: rows 0..n−2 are contrasts, row n−1 is ones / √n."""
    h = np.zeros((n, n))
    for k in range(1, n):
        h[k - 1, :k] = 1.0
        h[k - 1, k] = -k
        h[k - 1] /= np.sqrt(k * (k + 1.0))
    h[n - 1] = 1.0 / np.sqrt(n)
    return h


def _to_sampler(thetas: np.ndarray) -> np.ndarray:
    """θ ``(C, A, F)`` -> η flattened ``(C, A·F)``."""
    h = helmert_basis(thetas.shape[1])
    return (h @ thetas).reshape(len(thetas), -1)


def _from_sampler(x: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """η flattened ``(C, A·F)`` -> θ ``(C, A, F)``."""
    h = helmert_basis(shape[0])
    return h.T @ x.reshape(len(x), *shape)


def _hmc_prior_state(domain: Domain, config: LearnerConfig,
                     samples: np.ndarray) -> HMCEngineState:
    """Where the chains of the first resample start: at the last ``n_chains`` of the prior draws
    ``samples (M, A, F)``, with the step size 0.3 σ and the prior variances as inverse mass."""
    # per feature the prior variance is the same for every action, so the Helmert rotation of
    # the sampler's coordinates leaves the diagonal unchanged
    return HMCEngineState(chain_positions=_to_sampler(samples[-config.n_chains :]),
                          step_size=0.3 * float(np.sqrt(config.prior_sigma2)),
                          inv_mass=flat_prior(domain, config)[1])


def hmc_init(domain: Domain, config: LearnerConfig, rng: np.random.Generator) -> Posterior:
    """The HMC engine's start: ``n_chains × n_samples`` draws from the prior, and chains
    standing at the last ``n_chains`` of them (:func:`core.engine.prior_draws`)."""
    samples, noise, lp = prior_draws(domain, config, rng)
    return Posterior(
        samples=samples, log_post=lp, state=_hmc_prior_state(domain, config, samples),
        n_answers=0, provenance="prior", based_on=0,
        diagnostics={"acceptance": 1.0, "ess": float(len(samples)), "divergences": 0,
                     "seconds": 0.0},
        noise=noise,
    )


def log_posterior_fn(
    domain: Domain, config: LearnerConfig, likelihood: ISLikelihood
):
    """η = H θ flattened ``(C, A·F)`` -> (log posterior ``(C,)``, gradient in η ``(C, A·F)``)."""
    A, F = domain.theta_shape
    h = helmert_basis(A)
    prior = prior_density_fn(domain, config)

    def fn(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = h.T @ x.reshape(len(x), A, F)
        lp, glp = prior(theta)
        ll, gll = likelihood(theta)
        grad = glp.reshape(len(x), A, F) + gll
        return lp + ll, (h @ grad).reshape(len(x), A * F)

    return fn


def _surrogate(
    domain: Domain,
    config: LearnerConfig,
    queries: Sequence[Query],
    y: np.ndarray,
    draws: np.ndarray,
    rng: np.random.Generator,
) -> ISLikelihood:
    """The likelihood surrogate of ``queries``/``y``, its rollouts proposed by
    ``config.n_references`` references picked at random among ``draws (M, A, F)``."""
    refs = draws[rng.choice(len(draws), size=config.n_references,
                            replace=len(draws) < config.n_references)]
    return ISLikelihood(domain, queries, y, refs, config.n_rollouts_per_reference,
                        config.learner_sigma_r, rng, config.scale(domain), config.lapse)


def held_out_log_posterior(
    domain: Domain,
    config: LearnerConfig,
    queries: Sequence[Query],
    y: np.ndarray,
    samples: np.ndarray,
    rng: np.random.Generator,
) -> np.ndarray:
    """log prior + log likelihood of every draw ``samples (M, A, F)`` -> ``(M,)``, the likelihood
    from a second surrogate: fresh rollouts proposed by references picked among the draws.
    ``queries`` and ``y (D,)`` are the answered (non-skipped) queries and their targets.

    Why not the sampler's own energies: its surrogate's Monte-Carlo noise is frozen for the whole
    resample and the chains drift towards draws that happen to fit it, so the draw the sampler
    scores highest is biased towards lucky fits (a winner's curse over the draws; measured in
    docs/results.md). Noise the draws were never chosen by cannot favour them.
    """
    held_out = _surrogate(domain, config, queries, y, samples, rng)
    lp, _ = prior_log_density(domain, config, samples)
    return lp + held_out.log_likelihood(samples)


def hmc_update(
    domain: Domain,
    config: LearnerConfig,
    queries: Sequence[Query],
    choices: Sequence[str],
    previous: Posterior,
    rng: np.random.Generator,
) -> Posterior:
    """The HMC engine's resample given all answers so far, warm-started from ``previous``:
    its chains continue where ``previous.state`` left them, with its step size and mass matrix
    (from the prior's: ``n_warmup_first`` warm-up transitions, else ``n_warmup``).

    ``queries`` and ``choices`` are aligned; "skip" answers carry no data, "equal" is y = ½.
    The returned ``log_post`` (which picks the MAP draw) is estimated on rollouts independent of
    the sampler's when ``config.independent_map`` (see :func:`held_out_log_posterior`).
    Returns ``n_chains × n_samples`` draws, their :class:`core.model.HMCEngineState` (the
    chains' last positions, the adapted step size, the draws' regularised covariance as the
    next inverse mass) and ``diagnostics`` acceptance, ess, divergences, seconds.
    A ``previous`` of another engine (no chains) is started from as from the prior, its
    chains at the last ``n_chains`` of its draws.
    """
    t0 = time.perf_counter()
    keep, y = choice_targets(choices)
    used = [queries[i] for i in keep]
    likelihood = _surrogate(domain, config, used, y, previous.samples, rng)
    fn = log_posterior_fn(domain, config, likelihood)
    state = previous.state
    first = previous.n_answers == 0 or not isinstance(state, HMCEngineState)
    if not isinstance(state, HMCEngineState):
        state = _hmc_prior_state(domain, config, previous.samples)
    result = sample(
        rng,
        state.chain_positions,
        fn,
        n_warmup=config.n_warmup_first if first else config.n_warmup,
        n_samples=config.n_samples,
        n_steps=config.n_leapfrog,
        step_size=state.step_size,
        inv_mass=state.inv_mass,
        de_jump=config.de_jump,
    )
    A, F = domain.theta_shape
    samples = _from_sampler(result.samples.reshape(-1, A * F), (A, F))
    log_post = result.logdensity.reshape(-1)
    if config.independent_map and len(used):
        log_post = held_out_log_posterior(domain, config, used, y, samples, rng)
    return Posterior(
        samples=samples,
        log_post=log_post,
        state=HMCEngineState(
            chain_positions=result.state.position.copy(),
            step_size=result.step_size,
            inv_mass=regularised_covariance(result.samples.reshape(-1, A * F)),
        ),
        n_answers=len(choices),
        provenance="sampled",
        based_on=previous.n_answers,
        diagnostics={
            "acceptance": result.acceptance,
            "ess": result.ess,
            "divergences": result.divergences,
            "seconds": time.perf_counter() - t0,
        },
    )


#: the paper's sampler: HMC on the importance-sampling surrogate
HMC = Engine("hmc", hmc_init, hmc_update)


def engine_for(config: LearnerConfig) -> Engine:
    """The engine ``config`` asks for: the mixture of both models of a person where the outcome
    model is kept (``outcome_prior`` > 0), else SMC (``smc``), else HMC."""
    if config.outcome_prior > 0:
        return MIXTURE
    return SMC if config.smc else HMC


def prior_posterior(domain: Domain, config: LearnerConfig, rng: np.random.Generator) -> Posterior:
    """Draws from the prior, standing in for the posterior before any answer (``n_particles``
    of them for SMC, else ``n_chains × n_samples``), with the state of ``config``'s engine."""
    return engine_for(config).init(domain, config, rng)


def update_posterior(
    domain: Domain,
    config: LearnerConfig,
    queries: Sequence[Query],
    choices: Sequence[str],
    previous: Posterior,
    rng: np.random.Generator,
) -> Posterior:
    """The posterior given all answers so far, warm-started from ``previous``, by ``config``'s
    engine (:func:`engine_for`; :func:`hmc_update`, :func:`core.smc.smc_update`,
    :func:`core.mixture.mixture_update`).

    ``queries`` and ``choices`` are aligned and hold every answer so far; "skip" answers carry
    no data, "equal" is y = ½.
    """
    if len(queries) != len(choices):
        raise ValueError(f"{len(queries)} queries but {len(choices)} choices")
    return engine_for(config).update(domain, config, queries, choices, previous, rng)


def answer_log_likelihood(
    domain: Domain,
    config: LearnerConfig,
    samples: np.ndarray,
    query: Query,
    choice: str,
    rng: np.random.Generator,
    noise: np.ndarray | float | None = None,
) -> np.ndarray:
    """log P(choice | query, θ_i) for every draw ``samples (M, A, F)`` -> ``(M,)``.

    d(ξ, θ_i) is plain Monte Carlo over ``config.reweight_rollouts`` rollouts of θ_i from the
    query's start (with ``surprise_response``, the runs' exact surprise under θ_i, and ``rng``
    is not drawn from); "skip" carries no data (zeros). ``noise``: each draw's response noise
    ``(M,)`` (:meth:`Posterior.response_noise`); None: ``config.learner_sigma_r``.
    """
    keep, y = choice_targets([choice])
    if not len(keep):
        return np.zeros(len(samples))
    return monte_carlo_log_likelihood(domain, samples, [query], y, config.reweight_rollouts,
                                      config.learner_sigma_r if noise is None else noise, rng,
                                      config.scale(domain), config.lapse,
                                      surprise=config.surprise_response)


def reweight_posterior(
    base: Posterior, log_lik: np.ndarray, n_new: int, rng: np.random.Generator
) -> Posterior:
    """``base``'s draws weighted by the likelihood of answers it has not seen, then resampled.

    Sequential importance resampling: draw i gets weight w_i ∝ exp(``log_lik[i]``), the summed
    :func:`answer_log_likelihood` of the ``n_new`` answers after ``base``'s, and the ``M`` draws
    are resampled systematically to an equal-weight set of the same size ``(M, A, F)``. It costs
    a batched rollout per answer instead of a sampler run, so a query can be posed the moment a
    person answers while :func:`update_posterior` (which it does not replace) still runs.

    ``diagnostics["weight_ess"]`` is 1/Σw_i² (1 … M): the fewer distinct draws survive, the
    further the answers moved the posterior from ``base``. The result's ``provenance`` is
    ``"reweighted"``, ``based_on`` ``base.n_answers``; its ``state`` stays ``base``'s (an engine
    continues from ``base``, never from these).
    """
    M = len(base.samples)
    if np.shape(log_lik) != (M,):
        raise ValueError(f"log_lik must have shape ({M},), got {np.shape(log_lik)}")
    w = np.exp(log_lik - log_lik.max())
    w /= w.sum()
    idx = systematic_resample(w, rng)
    return Posterior(
        samples=base.samples[idx],
        log_post=(base.log_post + log_lik)[idx],
        state=base.state,
        n_answers=base.n_answers + n_new,
        provenance="reweighted",
        based_on=base.n_answers,
        diagnostics={
            "acceptance": float("nan"),
            "ess": float("nan"),
            "weight_ess": float(1.0 / np.sum(w * w)),
            "seconds": 0.0,
        },
        search=base.search,
        noise=None if base.noise is None else base.noise[idx],
    )

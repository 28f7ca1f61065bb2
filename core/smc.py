"""Sequential Monte Carlo over the answers: the posterior engine for long horizons.

The target after n answers is the model's posterior itself (docs/model.md, "Prior and
posterior"),

    π_n(θ) ∝ N(θ; μ, Σ_0) Π_{j<n} Φ(z_j)^{y_j} Φ(−z_j)^{1−y_j},  z_j = (d(ξ_B^j, θ) − d(ξ_A^j, θ)) / c,

with c the learner's response noise (``LearnerConfig.learner_sigma_r``). Unlike the HMC engine
(:mod:`core.posterior`) nothing rests on a shared set of reference rollouts: every evaluation of
d(ξ, θ) rolls θ itself out afresh (plain Monte Carlo, :func:`core.likelihood.monte_carlo_log_likelihood`).
Over K = 300 steps importance weights between policies collapse, but a policy's own rollouts
are always representative of it.

One update, from an equal-weight particle set for the first m answers to one for n ≥ m:

1. **Reweight** every particle by the likelihood of answers m..n−1 (fresh rollouts).
2. **Resample** systematically to N equal-weight particles.
3. **Rejuvenate** with ``smc_moves`` Metropolis–Hastings moves per particle that leave π_n
   invariant up to the Monte-Carlo error of its likelihood: a random walk scaled by the
   particles' own (shrunk) covariance, or with probability ``de_jump`` a differential-evolution
   jump θ + (θ_a − θ_b) between two other particles (mode swapping). Current and proposed θ
   are evaluated on the same fresh random numbers (common random numbers: similar policies
   then act alike, so the noise of the difference in log likelihood is much smaller than that
   of either), and the current particle is re-estimated at every move (Monte Carlo within
   Metropolis), so a particle cannot stick on one lucky over-estimate. The step scale adapts
   to an acceptance near 0.25 and carries over to the next update.

Where it approximates: Φ of a Monte-Carlo mean is not an unbiased estimate of the likelihood,
and re-estimating the current particle at every move targets no fixed density: it favours
policies whose runs vary little (log Φ of a noisy f̂* is on average far below log Φ of f*), so
the particles drift to large |θ| (docs/results.md). With
``LearnerConfig.smc_pseudo_marginal`` the particles keep their rollouts' random numbers instead
and target prior · E L̂ exactly (:mod:`core.pseudo_marginal`, :func:`rejuvenate_pseudo_marginal`,
optionally tempered, ``smc_min_ess``, and with global proposals, ``smc_independent``); and a few moves per answer do not mix a 100-dimensional posterior, they
keep the particles on the region the answers allow, which is what the selectors and the MAP
choice read. ``log_post`` is estimated once more on rollouts independent of the moves, so the
MAP particle is not chosen by the noise that accepted it.

Everything runs in prior-whitened coordinates u = (θ − μ) / σ, where the prior is N(0, I).

The engine (:data:`SMC`, ``init`` / ``update`` as :mod:`core.engine` describes): the particles
are the draws themselves (``Posterior.samples``, ``Posterior.noise``), and its state
(:class:`core.model.SMCEngineState`) the random walk's scale.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np

from core.domains.base import Domain
from core.engine import Engine, prior_draws
from core.hmc import regularised_covariance
from core.likelihood import choice_targets, monte_carlo_log_likelihood
from core.model import SMC_BLOCK_ITEMS, LearnerConfig, Posterior, Query, SMCEngineState
from core.pseudo_marginal import answer_log_likelihoods, new_keys

__all__ = ["systematic_resample", "smc_init", "smc_update", "SMC", "TARGET_ACCEPTANCE",
           "IndependenceProposal", "rejuvenate_pseudo_marginal"]

#: the random walk's step scale is adapted towards this acceptance
TARGET_ACCEPTANCE = 0.25
#: at most this many tempered steps per update of the pseudo-marginal engine (the last one
#: goes to β = 1 whatever its weights)
MAX_TEMPER_STEPS = 20


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices ``(M,)`` of a systematic resample of normalised ``weights (M,)``: one uniform,
    M evenly spaced points on the cumulative weights (lowest variance of the usual schemes)."""
    M = len(weights)
    positions = (rng.random() + np.arange(M)) / M
    return np.minimum(np.searchsorted(np.cumsum(weights), positions), M - 1)


class _Whitening:
    """θ ``(n, A, F)`` <-> u ``(n, A·F)`` = (θ − μ) / σ, the coordinates where the prior is
    N(0, I) and its log density, up to a constant, is −|u|²/2.

    When the learner infers its response noise c, u has one more coordinate,
    (log c − log c₀) / ``noise_log_sd`` (c₀ = ``learner_sigma_r``), whose prior is N(0, 1) too."""

    def __init__(self, domain: Domain, config: LearnerConfig) -> None:
        mean, sd = config.prior_moments(domain)
        self.mean, self.sd, self.shape = mean.reshape(-1), sd.reshape(-1), domain.theta_shape
        self.n_theta = len(self.mean)
        self.infers_noise = config.infers_noise
        self.log_c0, self.log_c_sd = np.log(config.learner_sigma_r), config.noise_log_sd
        self.fixed_noise = config.learner_sigma_r

    def to_u(self, theta: np.ndarray, noise: np.ndarray | None = None) -> np.ndarray:
        """u of ``theta (n, A, F)`` and, when inferred, of each one's ``noise (n,)``."""
        u = (theta.reshape(len(theta), -1) - self.mean) / self.sd
        if not self.infers_noise:
            return u
        assert noise is not None  # c is inferred: the caller passes each particle's
        return np.column_stack([u, (np.log(noise) - self.log_c0) / self.log_c_sd])

    def to_theta(self, u: np.ndarray) -> np.ndarray:
        return (u[:, : self.n_theta] * self.sd + self.mean).reshape(len(u), *self.shape)

    def noise(self, u: np.ndarray) -> np.ndarray | float:
        """Each particle's response noise ``(n,)``, or the fixed one."""
        if not self.infers_noise:
            return self.fixed_noise
        return self.particle_noise(u)

    def particle_noise(self, u: np.ndarray) -> np.ndarray:
        """Each particle's inferred response noise ``(n,)`` (only when it is inferred)."""
        return np.exp(self.log_c0 + self.log_c_sd * u[:, self.n_theta])

    @staticmethod
    def log_prior(u: np.ndarray) -> np.ndarray:
        return -0.5 * (u * u).sum(1)


def _log_likelihood(domain: Domain, config: LearnerConfig, thetas: np.ndarray,
                    queries: Sequence[Query], y: np.ndarray, seed: int,
                    noise: np.ndarray | float | None = None,
                    rollouts: int | None = None, plug_in: bool = False) -> np.ndarray:
    """log P(D | θ) of ``thetas (P, A, F)`` on fresh rollouts drawn from ``seed`` -> ``(P,)``,
    with each policy's response ``noise (P,)`` (default: the config's fixed one); under the
    surprise response model exact, with no rollouts. The same seed and batch shape give every
    policy index the same random numbers. The queries go in blocks, so memory stays bounded
    however many answers there are. ``rollouts``: per policy and query (default
    ``smc_rollouts``). Noise-aware when ``config.smc_noise_aware`` unless
    ``plug_in`` (the scores that rank candidates: the MAP particle, the mode search)."""
    noise = config.learner_sigma_r if noise is None else noise
    rollouts = config.smc_rollouts if rollouts is None else rollouts
    total = np.zeros(len(thetas))
    per_query = len(thetas) * rollouts * (domain.K + 1) * domain.state_dim
    if config.surprise_response:  # the log-probabilities of every answered run's steps
        per_query = len(thetas) * 2 * domain.K * domain.theta_shape[0]
    block = max(1, SMC_BLOCK_ITEMS // per_query)
    rng = np.random.default_rng(seed)
    for lo in range(0, len(queries), block):
        total += monte_carlo_log_likelihood(
            domain, thetas, queries[lo : lo + block], y[lo : lo + block], rollouts,
            noise, rng, config.scale(domain), config.lapse, live_only=True,
            surprise=config.surprise_response,
            noise_aware=config.smc_noise_aware and not plug_in)
    return total


def _first_scale(dim: int) -> float:
    """The random walk's scale for the first moves in ``dim`` whitened coordinates."""
    return 2.38 / np.sqrt(dim)


def smc_init(domain: Domain, config: LearnerConfig, rng: np.random.Generator) -> Posterior:
    """The SMC engine's start: ``n_particles`` draws from the prior (with their response noise
    when inferred; :func:`core.engine.prior_draws`), and the first moves' scale, 2.38/√dim."""
    samples, noise, lp = prior_draws(domain, config, rng)
    dim = samples[0].size + (1 if config.infers_noise else 0)
    return Posterior(
        samples=samples, log_post=lp, state=SMCEngineState(step_size=_first_scale(dim)),
        n_answers=0, provenance="prior", based_on=0,
        diagnostics={"acceptance": 1.0, "ess": float(len(samples)), "seconds": 0.0},
        noise=noise, log_evidence=0.0,
    )


def smc_update(
    domain: Domain,
    config: LearnerConfig,
    queries: Sequence[Query],
    choices: Sequence[str],
    previous: Posterior,
    rng: np.random.Generator,
) -> Posterior:
    """Posterior after all ``choices`` from ``previous`` (equal-weight particles after its
    ``n_answers`` first answers): reweight, resample, rejuvenate.

    ``queries``/``choices`` are aligned and hold every answer so far ("skip" carries no data,
    "equal" is y = ½). Returns ``samples (N, A, F)``, N = ``config.n_particles``, with
    ``log_post (N,)`` estimated on independent rollouts, the state's ``step_size`` the random
    walk's adapted scale (``previous.state``'s is continued after the first answer, whichever
    engine's it is), ``log_evidence`` the estimate of log P(answers | model) (``previous``'s
    plus the log mean weight of the new answers), and
    ``diagnostics``: ``weight_ess`` (of the reweighting, 1 … N), ``acceptance`` (of the moves),
    ``unique`` (distinct particles after them), ``ess`` (= weight_ess, for the engines' common
    reports), ``seconds``, and the inferred noise's quantiles. Called by
    :func:`core.posterior.update_posterior`, which checks the arguments.
    """
    t0 = time.perf_counter()
    N = config.n_particles
    m = previous.n_answers
    keep, y = choice_targets(choices)
    used = [queries[i] for i in keep]
    new = keep >= m
    white = _Whitening(domain, config)

    theta, noise = previous.samples, previous.noise
    if config.smc_pseudo_marginal and not domain.vectorised:
        raise ValueError("LearnerConfig.smc_pseudo_marginal needs a vectorised domain (its "
                         f"particles' rollouts are replayed from stored keys); {domain.name!r} "
                         "is not")
    carried = _carried_estimates(previous, N, int((~new).sum())) \
        if config.smc_pseudo_marginal else None
    if len(theta) != N:  # e.g. an HMC posterior or another particle count: resample to N
        pick = rng.choice(len(theta), size=N, replace=len(theta) < N)
        theta, noise = theta[pick], None if noise is None else noise[pick]
    if config.infers_noise and noise is None:  # a posterior made with c fixed
        noise = config.sample_noise(N, rng)
        carried = None
    noise = noise if config.infers_noise else None
    if config.smc_pseudo_marginal and carried is None:
        # no estimates carried (the prior, another engine's posterior): draw keys for the
        # answers the particles already stand for and estimate them once (exact for the prior)
        old = [used[i] for i in np.flatnonzero(~new)]
        keys = new_keys((N, len(old)), rng)
        carried = (keys, _answer_ll(domain, config, theta, old, y[~new], keys, noise, rng))
    # 1-2: reweight by the answers the particles have not seen, resample
    fresh = [used[i] for i in np.flatnonzero(new)]
    scale = previous.state.step_size if m else _first_scale(white.to_u(theta, noise).shape[1])
    refreshed = independent = float("nan")
    if carried is not None:  # pseudo-marginal: the new answers' own keys and estimates
        new_k = new_keys((N, len(fresh)), rng)
        new_ll = _answer_ll(domain, config, theta, fresh, y[new], new_k, noise, rng)
        carried = (np.concatenate([carried[0], new_k], axis=1),
                   np.concatenate([carried[1], new_ll], axis=1))
        u, carried, scale, rates, weight_ess, log_z = _tempered_pseudo_marginal(
            domain, config, white.to_u(theta, noise), carried, used, y, len(fresh), scale, rng)
        acceptance, refreshed = rates["acceptance"], rates["refreshed"]
        independent = rates["independent_acceptance"]
        log_evidence = (previous.log_evidence or 0.0) + log_z
    else:
        logw = _log_likelihood(domain, config, theta, fresh, y[new], int(rng.integers(2**63)),
                               noise, config.evidence_rollouts or config.smc_rollouts)
        # the model's evidence: the log mean weight of the new answers under the equal-weight
        # particles of the old ones, added up over the updates
        log_evidence = (previous.log_evidence or 0.0) + float(logw.max() + np.log(
            np.mean(np.exp(logw - logw.max()))))
        w = np.exp(logw - logw.max())
        w /= w.sum()
        weight_ess = float(1.0 / np.sum(w * w))
        idx = systematic_resample(w, rng)
        theta, noise = theta[idx], None if noise is None else noise[idx]
        # 3: rejuvenate in whitened coordinates
        u = white.to_u(theta, noise)
        u, scale, acceptance = rejuvenate(domain, config, u, used, y, scale, config.smc_moves,
                                          rng)
    # noise None: the config's fixed one (= white.noise(u) when c is not inferred)
    theta = white.to_theta(u)
    noise = white.particle_noise(u) if config.infers_noise else None
    log_post = white.log_prior(u) + _log_likelihood(domain, config, theta, used, y,
                                                    int(rng.integers(2**63)), noise,
                                                    plug_in=True)
    search = None
    if config.mode_search:
        search = search_mode(domain, config, previous.search, theta, log_post, used, y, rng,
                             float(np.median(noise)) if noise is not None else None)
    return Posterior(
        samples=theta,
        log_post=log_post,
        state=SMCEngineState(step_size=float(scale),
                             answer_keys=None if carried is None else carried[0],
                             answer_log_likelihoods=None if carried is None else carried[1]),
        n_answers=len(choices),
        provenance="sampled",
        based_on=m,
        diagnostics={
            "acceptance": acceptance,
            "ess": weight_ess,
            "weight_ess": weight_ess,
            "unique": float(len(np.unique(u, axis=0))),
            "seconds": time.perf_counter() - t0,
            **({"refreshed": refreshed} if carried is not None else {}),
            **({"independent_acceptance": independent}
               if carried is not None and config.smc_independent > 0 else {}),
            **(_noise_summary(noise) if noise is not None else {}),
        },
        search=search,
        noise=noise,
        log_evidence=log_evidence,
    )


#: sequential Monte Carlo over the answers with fresh rollouts
SMC = Engine("smc", smc_init, smc_update)


def _noise_summary(noise: np.ndarray) -> dict[str, float]:
    """The inferred response noise's median and 10 % / 90 % quantiles over the particles."""
    q10, q50, q90 = np.quantile(noise, [0.1, 0.5, 0.9])
    return {"noise_median": float(q50), "noise_q10": float(q10), "noise_q90": float(q90)}


def search_mode(
    domain: Domain,
    config: LearnerConfig,
    elites: np.ndarray | None,
    particles: np.ndarray,
    log_post: np.ndarray,
    queries: Sequence[Query],
    y: np.ndarray,
    rng: np.random.Generator,
    noise: float | None = None,
) -> np.ndarray:
    """Continue the cross-entropy search for the mode of π(θ | ``queries``, ``y``) from its
    ``elites (E, A, F)`` (``None``: start from the prior) -> the new elites ``(E, A, F)``.
    ``noise``: the response noise its likelihood assumes (an inferred c's median; default
    the config's fixed one): the search is over θ alone.

    Each of ``mode_iterations`` iterations draws ``mode_candidates`` candidates from a Gaussian
    fitted to the elites (in whitened coordinates, covariance shrunk towards its diagonal), puts
    the elites themselves, their mean and the four best ``particles (N, A, F)`` (by
    ``log_post (N,)``) among them, scores all on fresh rollouts and keeps the ``mode_elites``
    best. The search ranks candidates, so a likelihood that falls off a cliff misleads it less
    than it misleads a Metropolis step; and it persists across answers, as the mode moves
    little per answer.

    Why a search at all: in 100 dimensions posterior draws lie in the typical set, about d/2
    log units below the mode, and the best of a few dozen draws is still a typical one.
    """
    white = _Whitening(domain, replace(config, noise_log_sd=0.0))  # over θ alone
    dim = len(white.mean)
    E, M = config.mode_elites, config.mode_candidates
    if elites is None:
        centre, cov = np.zeros(dim), np.eye(dim)
        el = None
    else:
        el = white.to_u(elites)
    seeds = white.to_u(particles[np.argsort(-log_post)[:4]])
    for _ in range(config.mode_iterations):
        if el is not None:
            centre, cov = el.mean(axis=0), _elite_covariance(el)
        cand = centre + rng.standard_normal((M, dim)) @ np.linalg.cholesky(cov).T
        # the elites compete again on fresh rollouts (a good policy is kept while it keeps
        # scoring well, not lost to one lucky estimate), with their mean and the best particles
        old = [] if el is None else list(el)
        keep = np.array(old + [centre] + list(seeds))[: M - 1]
        cand[: len(keep)] = keep
        score = white.log_prior(cand) + _log_likelihood(
            domain, config, white.to_theta(cand), queries, y, int(rng.integers(2**63)), noise,
            plug_in=True)
        el = cand[np.argsort(-score)[:E]]
    if el is None:  # no iterations: the search stands where it stood
        return elites if elites is not None else config.sample_prior(domain, E, rng)
    return white.to_theta(el)


def rejuvenate(
    domain: Domain,
    config: LearnerConfig,
    u: np.ndarray,
    queries: Sequence[Query],
    y: np.ndarray,
    scale: float,
    n_moves: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, float, float]:
    """``n_moves`` Metropolis–Hastings moves of every particle ``u (N, A·F [+ 1 for c])``
    (prior-whitened, :class:`_Whitening`) targeting π(θ | ``queries``, ``y``); returns the particles, the adapted random-walk scale
    and the mean acceptance (NaN without moves)."""
    white = _Whitening(domain, config)
    N = len(u)
    accepted = []
    for _ in range(n_moves):
        chol = np.linalg.cholesky(regularised_covariance(u))
        step = scale * rng.standard_normal(u.shape) @ chol.T
        a, b = _two_others(N, rng)
        jump = rng.random(N) < config.de_jump
        proposal = np.where(jump[:, None], u + (u[a] - u[b]), u + step)
        seed = int(rng.integers(2**63))
        # the same seed for both: particle i and its proposal share their random numbers
        ll_now = _log_likelihood(domain, config, white.to_theta(u), queries, y, seed,
                                 white.noise(u))
        ll_new = _log_likelihood(domain, config, white.to_theta(proposal), queries, y, seed,
                                 white.noise(proposal))
        log_alpha = (ll_new + white.log_prior(proposal)) - (ll_now + white.log_prior(u))
        ok = np.log(rng.random(N)) < log_alpha
        u = np.where(ok[:, None], proposal, u)
        rate = float(ok[~jump].mean()) if (~jump).any() else TARGET_ACCEPTANCE
        accepted.append(float(ok.mean()))
        scale *= float(np.exp(rate - TARGET_ACCEPTANCE))
    return u, scale, float(np.mean(accepted)) if accepted else float("nan")


def _tempered_pseudo_marginal(
    domain: Domain,
    config: LearnerConfig,
    u: np.ndarray,
    carried: tuple[np.ndarray, np.ndarray],
    queries: Sequence[Query],
    y: np.ndarray,
    n_new: int,
    scale: float,
    rng: np.random.Generator,
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], float, dict[str, float], float, float]:
    """The pseudo-marginal reweight-resample-move by the last ``n_new`` answers, whose
    estimates ``carried`` already holds: in one step, or with ``smc_min_ess`` > 0 through
    tempered targets prior · Π_old L̂_j · Π_new L̂_j^β, each next β the largest whose weights
    keep an effective sample size of ``smc_min_ess`` · N (at most :data:`MAX_TEMPER_STEPS`
    steps), with ``smc_moves`` moves after each. Returns the particles, their keys and
    estimates, the scale, the moves' mean rates (``acceptance``, ``refreshed``, and
    ``independent_acceptance`` of the independence proposals alone; NaN where there were none),
    the smallest weight ESS and the log evidence of the new answers."""
    N, D = carried[1].shape
    power = np.ones(D)
    beta, log_z, min_ess = 0.0, 0.0, float(N)
    acc, ref, glob = [], [], []
    for step in range(MAX_TEMPER_STEPS):
        s = carried[1][:, D - n_new:].sum(axis=1)
        nxt = 1.0
        if config.smc_min_ess > 0 and step < MAX_TEMPER_STEPS - 1:
            nxt = _next_temperature(s, beta, config.smc_min_ess * N)
        logw = (nxt - beta) * s
        log_z += float(logw.max() + np.log(np.mean(np.exp(logw - logw.max()))))
        w = np.exp(logw - logw.max())
        w /= w.sum()
        min_ess = min(min_ess, float(1.0 / np.sum(w * w)))
        idx = systematic_resample(w, rng)
        u, carried = u[idx], (carried[0][idx], carried[1][idx])
        beta = nxt
        power[D - n_new:] = beta
        u, carried, scale, a, r, g = rejuvenate_pseudo_marginal(
            domain, config, u, carried, queries, y, scale, config.smc_moves, rng, power)
        acc.append(a)
        ref.append(r)
        glob.append(g)
        if beta >= 1.0:
            break
    rates = {"acceptance": _mean_or_nan(acc), "refreshed": _mean_or_nan(ref),
             "independent_acceptance": _mean_or_nan(glob)}
    return u, carried, scale, rates, min_ess, log_z


def _next_temperature(s: np.ndarray, beta: float, min_ess: float) -> float:
    """The largest β' in (``beta``, 1] whose weights exp((β' − β) s) keep an effective sample
    size of ``min_ess`` (bisection; 1 when even β' = 1 keeps it)."""
    def ess(b: float) -> float:
        lw = (b - beta) * s
        w = np.exp(lw - lw.max())
        return float(w.sum() ** 2 / np.sum(w * w))

    if ess(1.0) >= min_ess:
        return 1.0
    lo, hi = beta, 1.0
    for _ in range(30):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ess(mid) >= min_ess else (lo, mid)
    return max(lo, beta + 1e-6)


def _carried_estimates(previous: Posterior, n: int, answers: int
                       ) -> tuple[np.ndarray, np.ndarray] | None:
    """The pseudo-marginal keys and estimates ``(n, answers)`` each ``previous`` carries for
    its particles, or ``None`` when it carries none that fit (another engine, another particle
    count, a provisional reweighting)."""
    state = previous.state
    if not isinstance(state, SMCEngineState) or previous.provenance == "reweighted":
        return None
    keys, ll = state.answer_keys, state.answer_log_likelihoods
    if keys is None or ll is None or len(previous.samples) != n or keys.shape != (n, answers):
        return None
    return np.asarray(keys, dtype=np.uint64), np.asarray(ll, dtype=np.float64)


def _answer_ll(domain: Domain, config: LearnerConfig, thetas: np.ndarray,
               queries: Sequence[Query], y: np.ndarray, keys: np.ndarray,
               noise: np.ndarray | float | None, rng: np.random.Generator) -> np.ndarray:
    """log L̂_j of each answer under each of ``thetas`` with its ``keys (P, D)`` -> ``(P, D)``
    (:func:`core.pseudo_marginal.answer_log_likelihoods` with the config's settings)."""
    noise = config.learner_sigma_r if noise is None else noise
    return answer_log_likelihoods(domain, thetas, queries, y, keys, config.smc_rollouts, noise,
                                  config.scale(domain), config.lapse, rng,
                                  noise_aware=config.smc_noise_aware)


def rejuvenate_pseudo_marginal(
    domain: Domain,
    config: LearnerConfig,
    u: np.ndarray,
    carried: tuple[np.ndarray, np.ndarray],
    queries: Sequence[Query],
    y: np.ndarray,
    scale: float,
    n_moves: int,
    rng: np.random.Generator,
    power: np.ndarray | None = None,
) -> tuple[np.ndarray, tuple[np.ndarray, np.ndarray], float, float, float, float]:
    """``n_moves`` pseudo-marginal moves of every particle ``u (N, ·)`` with its ``carried``
    keys and estimates ``(N, D)`` of the answers ``queries``, ``y`` (:mod:`core.pseudo_marginal`):
    each move is a θ-move with the particle's own random numbers (:func:`rejuvenate`'s random
    walk or differential-evolution jump, or with probability ``smc_independent`` an independence
    proposal, accepted on prior × Π_j L̂_j(θ', U_j)), then a refresh of every answer's random
    numbers, each accepted on its own by L̂_j(θ, U'_j) / L̂_j(θ, U_j). Returns the particles,
    their keys and estimates, the adapted scale, the θ-moves' mean acceptance, the refreshes'
    and the independence proposals' alone (NaN without any). ``power (D,)``: the target takes
    answer j's estimate to this power (a tempered target; default 1 for every answer)."""
    white = _Whitening(domain, config)
    N = len(u)
    keys, ll = carried
    power = np.ones(keys.shape[1]) if power is None else power
    accepted, refreshed, global_accepted = [], [], []
    for _ in range(n_moves):
        chol = np.linalg.cholesky(regularised_covariance(u))
        step = scale * rng.standard_normal(u.shape) @ chol.T
        a, b = _two_others(N, rng)
        jump = rng.random(N) < config.de_jump
        proposal = np.where(jump[:, None], u + (u[a] - u[b]), u + step)
        # independence proposals from the particles' Gaussian, widened: a global move whose
        # density enters the acceptance (the population is fixed during the move)
        wide = (rng.random(N) < config.smc_independent) & ~jump
        log_q = np.zeros(N)
        if wide.any():
            independence = IndependenceProposal(u.mean(axis=0), config.smc_independent_width
                                                * chol, config.smc_independent_df)
            proposal = np.where(wide[:, None], independence.draw(N, rng), proposal)
            log_q = np.where(wide, independence.log_density(u)
                             - independence.log_density(proposal), 0.0)
        ll_new = _answer_ll(domain, config, white.to_theta(proposal), queries, y, keys,
                            white.noise(proposal), rng)
        log_alpha = ((ll_new @ power + white.log_prior(proposal))
                     - (ll @ power + white.log_prior(u))) + log_q
        ok = np.log(rng.random(N)) < log_alpha
        u = np.where(ok[:, None], proposal, u)
        ll = np.where(ok[:, None], ll_new, ll)
        walk = ~jump & ~wide
        rate = float(ok[walk].mean()) if walk.any() else TARGET_ACCEPTANCE
        accepted.append(float(ok.mean()))
        if wide.any():
            global_accepted.append(float(ok[wide].mean()))
        scale *= float(np.exp(rate - TARGET_ACCEPTANCE))
        if keys.shape[1]:  # every answer's random numbers afresh, each accepted on its own
            fresh = new_keys(keys.shape, rng)
            ll_fresh = _answer_ll(domain, config, white.to_theta(u), queries, y, fresh,
                                  white.noise(u), rng)
            take = np.log(rng.random(keys.shape)) < power * (ll_fresh - ll)
            keys, ll = np.where(take, fresh, keys), np.where(take, ll_fresh, ll)
            refreshed.append(float(take.mean()))
    return (u, (keys, ll), scale, _mean_or_nan(accepted), _mean_or_nan(refreshed),
            _mean_or_nan(global_accepted))


@dataclass(frozen=True)
class IndependenceProposal:
    """The pseudo-marginal kernel's global move: draws around the particles' ``mean (P,)`` with
    scale matrix ``chol`` ``(P, P)`` (lower-triangular) cholᵀ, Gaussian (``df`` 0) or a
    multivariate t with ``df`` degrees of freedom; its density enters the acceptance."""

    mean: np.ndarray
    chol: np.ndarray
    df: float

    def draw(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws ``(n, P)`` (a t draw is a Gaussian one over √(χ²_df / df))."""
        z = rng.standard_normal((n, len(self.mean)))
        if self.df > 0:
            z = z / np.sqrt(rng.chisquare(self.df, size=n) / self.df)[:, None]
        return self.mean + z @ self.chol.T

    def log_density(self, x: np.ndarray) -> np.ndarray:
        """log density, up to a constant, at every row of ``x (n, P)`` -> ``(n,)``."""
        z = np.linalg.solve(self.chol, (x - self.mean).T)
        r2 = (z * z).sum(axis=0)
        if self.df <= 0:
            return -0.5 * r2
        return -0.5 * (self.df + x.shape[1]) * np.log1p(r2 / self.df)


def _mean_or_nan(values: list[float]) -> float:
    """The mean of the values that are not NaN, or NaN when none is."""
    kept = [v for v in values if not np.isnan(v)]
    return float(np.mean(kept)) if kept else float("nan")


def _elite_covariance(elites: np.ndarray) -> np.ndarray:
    """The elites' covariance ``(P, P)`` from ``elites (E, P)``, E < P: 30 % of it replaced by
    its diagonal and a ridge of 1e-3, so that the next candidates also explore outside the
    few directions E points span (the weights of the prototype this search was measured with)."""
    c = np.cov(elites, rowvar=False)
    return 0.7 * c + 0.3 * np.diag(np.diag(c)) + 1e-3 * np.eye(elites.shape[1])


def _two_others(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """For each i < ``n`` (≥ 3) two distinct indices a_i, b_i, both ≠ i -> ``(n,), (n,)``."""
    r1 = rng.integers(1, n, size=n)
    r2 = rng.integers(1, n - 1, size=n)
    r2 = np.where(r2 >= r1, r2 + 1, r2)
    i = np.arange(n)
    return (i + r1) % n, (i + r2) % n

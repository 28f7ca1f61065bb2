"""Data objects of the learner: its settings, a posed query and a posterior sample set.

All are frozen dataclasses of numpy arrays with ``to_dict`` / ``from_dict`` round trips through
JSON-able Python values, so the service can store them and restore a sampler exactly.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields
from typing import Any, ClassVar, Literal

import numpy as np

from core.domains.base import Domain
from core.selector_registry import SELECTOR_SETTING_RANGES, SELECTORS, SettingRange, StepUnits

__all__ = ["LearnerConfig", "Query", "Posterior", "RewardPosterior", "SETTING_RANGES",
           "SMC_BLOCK_ITEMS", "FRESH_ROLLOUT_STEP_WORK", "HMCEngineState", "SMCEngineState",
           "EngineState", "Provenance", "POSTERIOR_FORMAT"]

#: stored rollout numbers per block of answered queries the SMC engine evaluates at once
#: (the states of one block: 64 MB), so its memory does not grow with the answers
SMC_BLOCK_ITEMS = 8_000_000
#: the time of one step of a fresh rollout of one θ (the dynamics, the features, the action's
#: draw and its part of f) in policy evaluations, the unit of :meth:`LearnerConfig.step_work`:
#: Bicycle's SMC resample at 50 answers runs 2.4e9 rollout steps x A·F in 5.5 s where HMC's
#: 1.1e10 policy evaluations take 3.3 s, a ratio of 5.7 (``tpq bench posterior``, 2026-12-16)
FRESH_ROLLOUT_STEP_WORK = 6
#: the defaults of a learner that keeps both models of a person (``outcome_prior`` > 0): its
#: lapse (at least) and the paper model's rollouts per particle for its evidence
MIXTURE_LAPSE = 0.02
MIXTURE_EVIDENCE_ROLLOUTS = 16
#: how much dearer a state-step is where the domain steps its systems one by one
#: (``Domain.vectorised`` false, the pymunk domains): 65-70x (``bench/results/rollouts.json``)
SEQUENTIAL_STEP_FACTOR = 70


@dataclass(frozen=True)
class LearnerConfig:
    """Settings of the model, the sampler and the selectors (paper defaults where it has them)."""

    #: steps of each run a query shows, K (0: the domain's own ``Domain.K``). A domain allows
    #: the range ``Domain.K_range``; :meth:`domain_view` gives the domain with this K, which
    #: is what the queries, the selectors, the outcome model, the checks and the cost
    #: estimates of a session read
    segment_length: int = 0
    #: response noise σ_r (paper: σ_r² = 1); the automated expert answers with it
    sigma_r: float = 1.0
    #: the learner assumes response noise σ_r · noise_scale (paper: 1). Above 1 it tempers the
    #: probit: over K = 300 steps d differs between policies by hundreds, and Φ(f*/1) is a cliff
    noise_scale: float = 1.0
    #: the learner takes this share of answers for guesses: P(y) = λ/2 + (1 − λ) Φ(f*/σ)
    #: (paper: 0). It bounds what one answer the model cannot explain costs at log(λ/2)
    lapse: float = 0.0
    #: above 0 the learner infers its response noise c with θ (SMC only): each particle carries
    #: its own c, a priori log c ~ N(log(σ_r · noise_scale), ``noise_log_sd``²); 0: c is fixed
    #: at σ_r · noise_scale (paper)
    noise_log_sd: float = 0.0
    #: the learner's d(ξ, θ) is the surprise of ξ's own actions under π_θ, −Σ_t log π(a_t|s_t, θ)
    #: (the regret model of preference; :func:`core.likelihood.action_surprise`, SMC only),
    #: instead of ξ's expected distance to θ's runs (paper). c is then in nats
    surprise_response: bool = False
    # ---- the outcome response model (core.outcome, core.planning, core.mixture)
    #: the prior probability that the person judges by outcomes (a hidden reward r_w = w·ψ of
    #: what they see) rather than by a target policy (the paper's model): 0 learns only the
    #: paper's model (paper), 1 only the outcome model, in between both, the model chosen per
    #: person by its evidence (SMC only)
    outcome_prior: float = 0.0
    #: rollouts per particle and new answer of the paper model's SMC reweighting, whose log mean
    #: weight is its evidence (0: ``smc_rollouts``, the paper model alone). More where the
    #: evidence is compared with the outcome model's: Φ of a noisier estimate of d is flatter
    #: on average, and would understate how well a careful person's answers fit. The
    #: pseudo-marginal engine (``smc_pseudo_marginal``) does not read it: its evidence is its own
    #: weights', that of the model its particles sample
    evidence_rollouts: int = 0
    #: particles of the posterior over w, Metropolis moves per answer, prior sd σ_w of w
    outcome_particles: int = 512
    outcome_moves: int = 8
    outcome_prior_sd: float = 3.0
    #: the prior probability that a person who judges by outcomes looks past the K steps shown,
    #: to each run's whole episode (its policy continued to ``plan_horizon`` or T steps;
    #: ``core.outcome``): 0 only the shown
    #: steps, 1 only whole episodes, in between the form is inferred per person. Rollouts that
    #: continue each run of an answered query or a candidate, for its looking-ahead contrast
    outcome_ahead_prior: float = 0.0
    #: EBC and BALD add this many times the information an answer carries about which model
    #: the person follows, I(y; model | q), to a candidate's score (0: the joint score alone)
    select_model_weight: float = 0.0
    ahead_rollouts: int = 4
    #: the planner (core.planning): draws of w planned for, candidates per draw and elites
    #: per draw of an iteration, iterations per answer, episodes per candidate, and the
    #: episodes' length (0: the domain's horizon T)
    plan_draws: int = 4
    plan_candidates: int = 16
    plan_elites: int = 8
    plan_iterations: int = 2
    plan_episodes: int = 4
    plan_horizon: int = 0
    #: the reported policy maximises the posterior mean return of r_w less this many posterior
    #: standard deviations of it (0: the mean, a risk-neutral person's choice)
    plan_caution: float = 1.0
    #: prior N(μ, σ² I) on θ (paper: σ² = 2, μ = 0)
    prior_sigma2: float = 2.0
    prior_mu: float = 0.0
    #: the prior is on the weights of the features divided by ``Domain.feature_scale`` (their
    #: spread over P̂0), i.e. θ_af ~ N(μ / s_f, σ² / s_f²); False: the paper's raw features
    feature_scaling: bool = False
    #: divide state differences by the domain's per-dimension scale (False = the paper's raw units)
    scaled_distance: bool = True
    # ---- posterior engine
    #: sequential Monte Carlo over the answers with fresh rollouts (:mod:`core.smc`); False:
    #: HMC on the importance-sampling surrogate (:mod:`core.posterior`, the paper's sampler)
    smc: bool = False
    #: SMC: particles, rejuvenating moves per answer, rollouts per particle and query
    n_particles: int = 48
    smc_moves: int = 3
    smc_rollouts: int = 2
    #: SMC: the particles are weighted and moved by the noise-aware likelihood
    #: Φ(f̂*/sqrt(c² + v̂)), v̂ the variance of the Monte-Carlo f̂* from its own rollouts
    #: (:func:`core.likelihood.monte_carlo_log_likelihood`); the MAP particle and the mode
    #: search still score with the plug-in Φ(f̂*/c). False: the plug-in everywhere (what
    #: each measures: docs/results.md, "Is the posterior calibrated?")
    smc_noise_aware: bool = False
    #: SMC: pseudo-marginal particles (:mod:`core.smc`): each particle keeps its own estimate
    #: of its log likelihood through reweighting and moves (a proposal is estimated afresh, the
    #: current particle is not), so the particles target the posterior under the expected
    #: estimated likelihood exactly. False: every move re-estimates both (Monte Carlo within
    #: Metropolis)
    smc_pseudo_marginal: bool = False
    #: SMC, pseudo-marginal only: above 0, an update whose answers would leave the weights an
    #: effective sample size below this share of the particles goes through tempered steps,
    #: each with ``smc_moves`` moves (0: one reweighting, whatever the weights)
    smc_min_ess: float = 0.0
    #: SMC, pseudo-marginal only: the share of each move's proposals drawn independently from
    #: the particles' Gaussian, widened ``smc_independent_width`` times (a global move; 0:
    #: random walk and jumps only)
    smc_independent: float = 0.0
    #: SMC, pseudo-marginal only: the independence proposals' standard deviations over the
    #: particles', and their degrees of freedom (0: a Gaussian; above 0, a multivariate t with
    #: that many, whose heavier tails reach further out)
    smc_independent_width: float = 1.5
    smc_independent_df: float = 0.0
    #: SMC: a persistent cross-entropy search for the posterior's mode, whose elites' mean is
    #: the reported policy (False: the best particle); candidates, elites, iterations per answer
    mode_search: bool = False
    mode_candidates: int = 48
    mode_elites: int = 12
    mode_iterations: int = 3
    #: the selectors draw their policy pairs (and EBC its P(y|q,θ)) from the search's elites
    #: instead of the posterior draws
    select_from_search: bool = False
    # ---- HMC sampler
    n_chains: int = 16
    n_warmup: int = 6
    n_samples: int = 10
    #: warm-up of the very first resample (from prior draws)
    n_warmup_first: int = 40
    n_leapfrog: int = 8
    #: probability of a mode-jumping differential-evolution move between chains per transition
    de_jump: float = 0.1
    #: reference policies whose mixture proposes the likelihood's rollouts, and rollouts of each
    n_references: int = 8
    n_rollouts_per_reference: int = 4
    #: score the draws for the MAP choice on a second, independent likelihood surrogate (False:
    #: the sampler's own energies, as in the paper)
    independent_map: bool = True
    # ---- selectors: their defaults (their ranges, meanings and costs: their entries in
    # core.selector_registry, which names the fields each one reads)
    #: candidate start states M of QBD and EBC
    n_candidates: int = 20
    #: rollout pairs per candidate for QBD's disagreement
    qbd_rollouts: int = 8
    #: posterior samples and rollouts per sample for EBC's P(y|q,θ)
    ebc_samples: int = 32
    ebc_rollouts: int = 4
    #: candidates BALD scores (with EBC's samples and rollouts for P(y|q,θ))
    bald_candidates: int = 100
    #: BALD screens this many starts from P̂0 per candidate and keeps those where the draws
    #: disagree most about the first action (1: no screening, the M starts drawn as EBC's)
    bald_screen: int = 1
    #: BALD pairs each candidate's first draw with a second drawn in proportion to how
    #: differently it acts at the start (False: a uniform pair, as EBC's)
    bald_split_pairs: bool = False
    #: rollouts per draw and query that weight the draws by answers the sampler has not seen yet
    #: (:func:`core.posterior.reweight_posterior`, the stand-in while a resample runs)
    reweight_rollouts: int = 8
    # ---- automated expert
    expert_rollouts: int = 64
    #: episodes for the MAP policy's estimated return
    eval_episodes: int = 20

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool):
                continue
            low = SETTING_RANGES[f.name][0]  # every field has a range (its test holds it)
            if not np.isfinite(v) or (v <= 0 and low > 0) or (v < 0 and low >= 0):
                need = "positive" if low > 0 else ">= 0" if low == 0 else "finite"
                raise ValueError(f"LearnerConfig.{f.name} must be {need} and finite, got {v!r}")
        if self.noise_log_sd < 0 or (self.noise_log_sd > 0 and not self.smc):
            raise ValueError("LearnerConfig.noise_log_sd (the response noise inferred with θ) must "
                             f"be >= 0 and needs the SMC engine (smc=true), got {self.noise_log_sd!r}"
                             f" with smc={self.smc}")
        if not 0.0 <= self.outcome_prior <= 1.0:
            raise ValueError(f"LearnerConfig.outcome_prior is a probability, got "
                             f"{self.outcome_prior!r}")
        if self.outcome_prior > 0 and not self.smc:
            raise ValueError("LearnerConfig.outcome_prior > 0 (the outcome response model) needs "
                             "the SMC engine (smc=true), whose evidence it is compared with")
        if not 0.0 <= self.outcome_ahead_prior <= 1.0:
            raise ValueError(f"LearnerConfig.outcome_ahead_prior is a probability, got "
                             f"{self.outcome_ahead_prior!r}")
        if self.smc_noise_aware and self.smc_rollouts < 2:
            raise ValueError("LearnerConfig.smc_noise_aware estimates the variance of f* from "
                             f"the rollouts and needs smc_rollouts >= 2, got {self.smc_rollouts}")
        if self.surprise_response and not self.smc:
            raise ValueError("LearnerConfig.surprise_response (the surprise response model) needs "
                             "the SMC engine (smc=true)")

    @classmethod
    def for_domain(cls, domain: Domain, **overrides: Any) -> LearnerConfig:
        """Defaults tuned to the domain's cost (Bicycle's K = 300 rollouts are 30× longer), at
        the query length the overrides choose (``segment_length``; ``ValueError`` for one the
        domain does not allow, naming the value and the range)."""
        domain = domain.with_segment_length(overrides.get("segment_length", 0))
        base: dict[str, Any] = {}
        if domain.K >= 100:
            base = dict(n_chains=8, n_references=4, n_rollouts_per_reference=2,
                        n_leapfrog=6, ebc_samples=16, ebc_rollouts=2, qbd_rollouts=4,
                        expert_rollouts=16, eval_episodes=8, reweight_rollouts=2)
        if domain.vectorised:
            # the SMC engine wherever rollouts are cheap: on Mountain Car, Cart-Pole and Acrobot
            # better than HMC in AUC and at 50 queries (20 runs each, docs/results.md) and 2-6x
            # faster per resample; the paper's HMC stays one --set smc=false away
            base |= dict(smc=True)
        if domain.K >= 100:
            # long queries (docs/learner.md, "Long horizons"): the mode search (whose elites
            # pose the queries), the prior on scaled features, a tempered probit with a lapse,
            # more rollouts per particle; chosen by measurement. (The search did not help on
            # the small domains: AUC 0.78/0.73/0.86 with it, 0.81/0.75/0.88 without.)
            base |= dict(mode_search=True, select_from_search=True, feature_scaling=True,
                         noise_scale=5.0, lapse=0.05, n_particles=32, smc_rollouts=4,
                         smc_moves=3,
                         # the planner's episodes: 1000 of the 30000 steps (a bicycle that
                         # stays up 1000 steps stays up), two per candidate
                         plan_horizon=1000, plan_episodes=2)
        if overrides.get("outcome_prior", 0) > 0:
            # both models of a person (core.mixture): one lapse for the one person, whom
            # neither model fits exactly, so that one answer a model cannot explain costs it
            # log(λ/2), not hundreds of nats of evidence (a Cart-Pole run lost 286 nats to one
            # answer its particles' 2-rollout estimates all got wrong); and the paper model's
            # evidence from 16 rollouts per particle and new answer
            base["lapse"] = max(base.get("lapse", 0.0), MIXTURE_LAPSE)
            base["evidence_rollouts"] = MIXTURE_EVIDENCE_ROLLOUTS
        base.update(overrides)
        config = cls(**base)
        if config.outcome_prior > 0 and not domain.reward_basis_names:
            raise ValueError(f"outcome_prior > 0 (the outcome response model) needs a reward basis"
                             f", which the domain {domain.name!r} does not declare "
                             "(Domain.reward_basis_names)")
        if domain.continuous and (config.outcome_prior > 0 or config.smc_pseudo_marginal):
            raise ValueError(f"the domain {domain.name!r} has continuous actions, whose Gaussian "
                             "policies neither the outcome model's planner (outcome_prior > 0) "
                             "nor the keyed rollouts of smc_pseudo_marginal take")
        if config.outcome_prior > 0 and config.outcome_ahead_prior > 0 and domain.stateful:
            raise ValueError(f"outcome_ahead_prior > 0 continues each run from its last state, "
                             f"which the domain {domain.name!r} cannot be started from")
        return config

    def array_sizes(self, domain: Domain, max_queries: int) -> dict[str, int]:
        """Elements of the largest array each part of the learner builds for a session of
        ``max_queries`` answers on ``domain`` at this configuration's K (:meth:`domain_view`)
        (what the memory needed grows with)."""
        domain = self.domain_view(domain)
        A, F = domain.theta_shape
        steps = (domain.K + 1) * domain.state_dim  # one stored rollout
        draws = self.n_draws
        if self.smc:  # a block of answered queries at a time (core.smc), rollouts and f
            engine = {"the likelihood's rollouts": 3 * self.n_particles * self.smc_rollouts
                      * steps * min(max_queries, max(1, SMC_BLOCK_ITEMS // (
                          self.n_particles * self.smc_rollouts * steps)))}
        else:
            engine = {
                "the likelihood's rollouts": max_queries * self.n_references
                * self.n_rollouts_per_reference * steps,
                "the sampler's kernel": self.n_chains * A * max_queries * self.n_references
                * self.n_rollouts_per_reference * domain.K,
            }
        return {
            **engine,
            "the posterior draws": draws * A * F,
            **{e.memory_part: e.memory(self, steps) for e in SELECTORS.values()},
            "the expert's rollouts": self.expert_rollouts * steps,
            "a provisional query's rollouts": draws * self.reweight_rollouts * steps,
            "an evaluation's episodes": self.eval_episodes * A * F,
        }

    def step_work(self, domain: Domain, max_queries: int) -> dict[str, int]:
        """Work of each part of one learning step of a session of ``max_queries`` answers on
        ``domain``, in policy evaluations (A·F multiply-adds: one step of one θ over a stored
        rollout; a step of a fresh rollout counts ``FRESH_ROLLOUT_STEP_WORK`` of them), at its
        largest (the first resample warms up longest, the last one sees every answer).

        What the time of a step grows with: the resample is the gradient of the likelihood
        over every reference rollout of every answered query, for every leapfrog step of every
        chain and transition (:mod:`core.posterior`); with ``smc``, fresh rollouts of every
        particle for every answered query, twice per move (:mod:`core.smc`). At this
        configuration's K (:meth:`domain_view`).
        """
        domain = self.domain_view(domain)
        A, F = domain.theta_shape
        per_step = A * F
        fresh = FRESH_ROLLOUT_STEP_WORK * per_step  # one step of a new rollout of one θ
        if not domain.vectorised:
            fresh *= SEQUENTIAL_STEP_FACTOR
        rollouts = self.n_references * self.n_rollouts_per_reference * domain.K * per_step

        def d_work(n_rollouts: int) -> int:
            """The learner's d of one query under one θ: ``n_rollouts`` fresh rollouts, or under
            the surprise model the two runs' own steps, one policy evaluation each."""
            return 2 * domain.K * per_step if self.surprise_response else \
                n_rollouts * domain.K * fresh

        transitions = max(
            (self.n_warmup_first + self.n_samples) * 1, (self.n_warmup + self.n_samples) * max_queries
        )  # × answered queries: 1 in the first resample, max_queries in the last
        draws = self.n_draws
        resample = self.n_chains * transitions * (self.n_leapfrog + 1) * rollouts
        if self.smc:  # reweighting, two evaluations per move, the MAP's: all rollouts of all answers
            evaluations = (2 * self.smc_moves + 2) * self.n_particles
            if self.mode_search:
                evaluations += self.mode_iterations * self.mode_candidates
            resample = evaluations * max_queries * d_work(self.smc_rollouts)
            if self.outcome_prior > 0:  # the paper model's evidence, and the planner's episodes
                resample += self.n_particles * d_work(self.evidence_rollouts)
                targets = self.plan_draws + 1
                pool = targets * (self.plan_candidates + self.plan_elites)
                resample += (self.plan_iterations * pool * self.plan_episodes
                             * (self.plan_horizon or domain.T) * fresh)
        # the looking-ahead form: each new answer's runs and each candidate's, continued
        ahead_steps = min(self.plan_horizon or domain.T, domain.T) - domain.K
        ahead = 2 * self.ahead_rollouts * max(ahead_steps, 0) * fresh \
            if self.outcome_prior > 0 and self.outcome_ahead_prior > 0 else 0
        resample += ahead
        units = StepUnits(fresh=fresh, ahead=ahead, d_work=d_work)
        return {
            "one resample": resample,
            **{e.work_part: e.work(self, domain, units) for e in SELECTORS.values()},
            "a provisional query's reweighting": draws * d_work(self.reweight_rollouts),
            "the expert's answer": 2 * self.expert_rollouts * domain.K * fresh,
            "an evaluation": self.eval_episodes * domain.T * fresh,
        }

    @property
    def learner_sigma_r(self) -> float:
        """The response noise the learner assumes, σ_r · ``noise_scale``."""
        return self.sigma_r * self.noise_scale

    @property
    def infers_noise(self) -> bool:
        """Whether every draw carries its own response noise c (``noise_log_sd`` > 0)."""
        return self.noise_log_sd > 0

    def sample_noise(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws of the response noise c from its prior -> ``(n,)``."""
        return self.learner_sigma_r * np.exp(self.noise_log_sd * rng.standard_normal(n))

    @property
    def n_draws(self) -> int:
        """Draws a posterior holds: SMC's particles, or HMC's chains × kept draws."""
        return self.n_particles if self.smc else self.n_chains * self.n_samples

    def prior_moments(self, domain: Domain) -> tuple[np.ndarray, np.ndarray]:
        """Mean and standard deviation of every weight under the prior, each ``(A, F)``."""
        s = domain.feature_scale if self.feature_scaling else np.ones(domain.n_features)
        shape = domain.theta_shape
        return (np.broadcast_to(self.prior_mu / s, shape).copy(),
                np.broadcast_to(np.sqrt(self.prior_sigma2) / s, shape).copy())

    def sample_prior(self, domain: Domain, n: int, rng: np.random.Generator) -> np.ndarray:
        """``n`` draws of θ from the prior -> ``(n, A, F)``."""
        mean, sd = self.prior_moments(domain)
        return mean + sd * rng.standard_normal((n, *domain.theta_shape))

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LearnerConfig:
        known = {f.name for f in fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown learner settings: {', '.join(sorted(unknown))}")
        return cls(**d)

    def domain_view(self, domain: Domain) -> Domain:
        """``domain`` with this configuration's query length (:attr:`segment_length`; 0: the
        domain itself), what every part of a session reads K from: ``ValueError`` for a
        length outside the domain's ``K_range``."""
        return domain.with_segment_length(self.segment_length)

    def scale(self, domain: Domain) -> np.ndarray:
        """The per-dimension state scale used in f."""
        return domain.state_scale if self.scaled_distance else np.ones(domain.state_dim)


#: the range of every setting that a person would ever need, ``(low, high, what it is)``: the
#: REST API and the CLI refuse values outside it (``LearnerConfig`` itself takes any valid value)
SETTING_RANGES: dict[str, SettingRange] = {
    "segment_length": (0, 100_000, "steps of each run a query shows, K (0: the domain's own; "
                                   "each domain allows its own range, GET /api/v1/domains)"),
    "sigma_r": (1e-3, 1e3, "response noise σ_r of the probit (paper: 1)"),
    "noise_scale": (1e-3, 1e4, "the learner assumes response noise σ_r·noise_scale (paper: 1; "
                               "in nats with surprise_response)"),
    "lapse": (0.0, 0.5, "share of answers the learner takes for guesses (paper: 0)"),
    "noise_log_sd": (0.0, 3.0, "the learner infers its response noise c with θ, log c ~ "
                               "N(log(σ_r·noise_scale), this²) (SMC only; 0: c fixed, the paper)"),
    "surprise_response": (0, 1, "the learner compares the runs by how surprising their actions "
                                "are under θ, −Σ log π(a|s) (SMC only; false: their distance to "
                                "θ's runs, the paper)"),
    "outcome_prior": (0.0, 1.0, "prior probability that the person judges by outcomes, a hidden "
                                "reward of what they see (0: only the paper's target-policy "
                                "model; 1: only the outcome model)"),
    "evidence_rollouts": (0, 256, "rollouts per particle of the paper model's reweighting by a "
                                  "new answer, its evidence (0: smc_rollouts; the "
                                  "pseudo-marginal engine uses its own estimates)"),
    "outcome_particles": (16, 8192, "particles of the posterior over the reward weights w"),
    "outcome_moves": (0, 200, "Metropolis moves of the reward particles per answer"),
    "outcome_prior_sd": (1e-2, 1e3, "prior standard deviation of every reward weight"),
    "outcome_ahead_prior": (0.0, 1.0, "prior probability that a person who judges by outcomes "
                            "looks past the shown steps to each run's whole episode"),
    "ahead_rollouts": (1, 256, "continuations of each run for its looking-ahead contrast"),
    "plan_draws": (1, 64, "draws of the reward a policy is planned for"),
    "plan_candidates": (2, 1024, "candidate policies per draw and planning iteration"),
    "plan_elites": (1, 256, "elites per draw the planner keeps"),
    "plan_iterations": (0, 100, "planning iterations per answer"),
    "plan_episodes": (1, 256, "episodes per candidate policy when planning"),
    "plan_horizon": (0, 100_000, "steps of the planner's episodes (0: the domain's T)"),
    "plan_caution": (0.0, 10.0, "posterior standard deviations of the return the reported "
                                "policy's plan subtracts from its mean (0: the mean alone)"),
    "prior_sigma2": (1e-3, 1e3, "prior variance σ² of every weight (paper: 2)"),
    "prior_mu": (-100.0, 100.0, "prior mean μ of every weight (paper: 0)"),
    "feature_scaling": (0, 1, "prior on the weights of features divided by their spread over "
                              "the query starts (false: the paper's raw features)"),
    "smc": (0, 1, "sequential Monte Carlo with fresh rollouts (false: HMC on the "
                  "importance-sampling surrogate, the paper's)"),
    "n_particles": (3, 1024, "SMC particles (a differential-evolution move needs two others)"),
    "smc_moves": (0, 100, "SMC rejuvenating moves per answer"),
    "smc_rollouts": (1, 64, "SMC rollouts of each particle per query"),
    "smc_noise_aware": (0, 1, "SMC: weigh and move the particles by Φ(f̂*/sqrt(c² + v̂)), v̂ the "
                              "Monte-Carlo variance of f̂* (false: the plug-in Φ(f̂*/c))"),
    "smc_pseudo_marginal": (0, 1, "SMC: each particle keeps its own likelihood estimate "
                                  "through reweighting and moves (pseudo-marginal; false: "
                                  "re-estimated at every move)"),
    "smc_min_ess": (0.0, 0.99, "SMC, pseudo-marginal: temper an update whose weights' "
                               "effective sample size would fall below this share of the "
                               "particles (0: never)"),
    "smc_independent": (0.0, 1.0, "SMC, pseudo-marginal: share of proposals drawn from the "
                                  "particles' widened Gaussian (0: random walk and jumps only)"),
    "smc_independent_width": (0.1, 10.0, "SMC, pseudo-marginal: the independence proposals' "
                                         "standard deviations over the particles'"),
    "smc_independent_df": (0.0, 1000.0, "SMC, pseudo-marginal: the independence proposals' "
                                        "degrees of freedom (0: Gaussian, else multivariate t)"),
    "mode_search": (0, 1, "SMC: a cross-entropy search for the posterior mode, reported as the "
                          "MAP policy"),
    "mode_candidates": (2, 1024, "candidates per iteration of the mode search"),
    "mode_elites": (2, 1024, "elites the mode search keeps"),
    "mode_iterations": (0, 100, "iterations of the mode search per answer"),
    "select_from_search": (0, 1, "the selectors draw policy pairs from the mode search's elites"),
    "scaled_distance": (0, 1, "state differences in f divided by the domain's scale "
                              "(false: the paper's raw units)"),
    "n_chains": (1, 64, "HMC chains of the sampler"),
    "n_warmup": (0, 200, "warm-up transitions of every resample after the first"),
    "n_samples": (1, 200, "kept draws per chain"),
    "n_warmup_first": (1, 1000, "warm-up transitions of the first resample (from prior draws)"),
    "n_leapfrog": (1, 100, "leapfrog steps per HMC transition"),
    "de_jump": (0.0, 1.0, "probability of a differential-evolution jump per transition"),
    "n_references": (1, 64, "reference policies proposing the likelihood's rollouts"),
    "n_rollouts_per_reference": (1, 64, "rollouts of each reference policy per query"),
    "independent_map": (0, 1, "choose the MAP draw on an independent likelihood surrogate"),
    "reweight_rollouts": (1, 256, "rollouts per draw and answer that reweight a provisional query"),
    "expert_rollouts": (1, 4096, "rollouts of the automated expert's target policy per answer"),
    "eval_episodes": (1, 1000, "episodes for the MAP policy's estimated return"),
    # the selectors' own settings: their entries in core.selector_registry
    **SELECTOR_SETTING_RANGES,
}


def _arr(x: Any, dtype: Any = np.float64) -> np.ndarray:
    return np.asarray(x, dtype=dtype)


def actions_to_json(actions: np.ndarray) -> list[Any]:
    """Stored actions as JSON lists: discrete ``(..., K)`` ints as they are; continuous
    ``(..., K, U)`` floats with ``None`` for the NaN of a terminal system (JSON has no NaN)."""
    actions = np.asarray(actions)
    if np.issubdtype(actions.dtype, np.integer):
        return actions.tolist()
    return np.where(np.isnan(actions), np.array(None), actions.astype(object)).tolist()


def actions_from_json(x: Any, continuous: bool) -> np.ndarray:
    """:func:`actions_to_json`'s inverse: int64 for discrete actions, float64 (``None`` -> NaN)
    for a continuous domain's."""
    return np.asarray(x, dtype=np.float64 if continuous else np.int64)


@dataclass(frozen=True)
class Query:
    """A TPQ: ``start (S,)``, ``states (2, K+1, S)``, ``actions (2, K)`` int (``-1`` once
    terminal; a continuous domain's ``(2, K, U)`` float, NaN once terminal), ``thetas (2, A,
    F)`` the policies that made trajectory A (0) and B (1)."""

    start: np.ndarray
    states: np.ndarray
    actions: np.ndarray
    thetas: np.ndarray

    def to_dict(self) -> dict[str, Any]:
        return {
            "start": self.start.tolist(),
            "states": self.states.tolist(),
            "actions": actions_to_json(self.actions),
            "thetas": self.thetas.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Query:
        """``d["actions"]`` nested three deep (``(2, K, U)``) are a continuous domain's."""
        states = _arr(d["states"])
        continuous = np.ndim(np.asarray(d["actions"], dtype=object)) == 3
        return cls(_arr(d["start"]), states, actions_from_json(d["actions"], continuous),
                   _arr(d["thetas"]))


@dataclass(frozen=True)
class RewardPosterior:
    """Particles of the outcome model's posterior over w, and the policies planned for it.

    - ``weights (M, G)``: equal-weight draws of w after ``n_answers`` answers
    - ``log_evidence``: log P(the ``n_answers`` answers | outcome model), estimated by the SMC
      pass that placed the particles (0 before any answer)
    - ``step_size``: the random walk's scale, carried to the next update; ``acceptance``,
      ``weight_ess`` (the smallest effective sample size of a reweighting in the last update)
    - ``plans (J, A, F)``: softmax policies planned for J draws of w, ``plan_weights (J, G)``
      those draws, ``plan_values (J,)`` each plan's estimated mean reward per step under its
      own draw; ``policy (A, F)`` the policy planned for the posterior mean of w (the reported
      one); ``population (E, A, F)`` the planner's elites, its warm start after the next answer
      (:mod:`core.planning`), with ``population_basis (E, G)`` their measured mean ψ per step
      and ``population_counts (E,)`` the episodes that measured it. All ``None`` before the
      first plan.
    - ``ahead (M,)``: each particle's form, True where it looks past the shown steps;
      ``ahead_units (G,)`` the typical size of each term of a looking-ahead contrast in the
      shown form's units, the unit of that term for a particle that looks ahead; and
      ``ahead_contrasts (D, G)`` the looking-ahead contrasts of the D answers that carry data,
      in those units (:mod:`core.outcome`); all ``None`` for a myopic-only model
    """

    weights: np.ndarray
    log_evidence: float
    n_answers: int
    step_size: float
    acceptance: float = float("nan")
    weight_ess: float = float("nan")
    plans: np.ndarray | None = None
    plan_weights: np.ndarray | None = None
    plan_values: np.ndarray | None = None
    policy: np.ndarray | None = None
    population: np.ndarray | None = None
    population_basis: np.ndarray | None = None
    population_counts: np.ndarray | None = None
    ahead: np.ndarray | None = None
    ahead_units: np.ndarray | None = None
    ahead_contrasts: np.ndarray | None = None

    #: the fields the planner writes (:mod:`core.planning`), carried unchanged by an update of w
    PLAN_FIELDS: ClassVar[tuple[str, ...]] = (
        "plans", "plan_weights", "plan_values", "policy", "population", "population_basis",
        "population_counts")

    @property
    def reward_weights(self) -> np.ndarray:
        """Every particle's w in the shown form's units, ``(M, G)``: a looking-ahead particle's
        divided by ``ahead_units`` (the reward it stands for, as the planner sees rewards)."""
        if self.ahead is None or self.ahead_units is None:
            return self.weights
        return np.where(self.ahead[:, None], self.weights / self.ahead_units, self.weights)

    @property
    def mean_weights(self) -> np.ndarray:
        """The posterior mean of w in the shown form's units, ``(G,)``."""
        return self.reward_weights.mean(axis=0)

    @property
    def ahead_probability(self) -> float | None:
        """The posterior probability that the person looks past the shown steps (None for a
        myopic-only model)."""
        return None if self.ahead is None else float(np.mean(self.ahead))

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "weights": self.weights.tolist(), "log_evidence": float(self.log_evidence),
            "n_answers": int(self.n_answers), "step_size": float(self.step_size),
            "acceptance": _finite_or_none(self.acceptance),
            "weight_ess": _finite_or_none(self.weight_ess)}
        for name in (*self.PLAN_FIELDS, "ahead", "ahead_units", "ahead_contrasts"):
            value = getattr(self, name)
            if value is not None:
                out[name] = value.tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RewardPosterior:
        optional = {name: None if d.get(name) is None else _arr(d[name])
                    for name in cls.PLAN_FIELDS}
        return cls(weights=_arr(d["weights"]), log_evidence=float(d["log_evidence"]),
                   n_answers=int(d["n_answers"]), step_size=float(d["step_size"]),
                   acceptance=_float_or_nan(d.get("acceptance")),
                   weight_ess=_float_or_nan(d.get("weight_ess")),
                   ahead=None if d.get("ahead") is None else np.asarray(d["ahead"], dtype=bool),
                   ahead_units=None if d.get("ahead_units") is None else _arr(d["ahead_units"]),
                   ahead_contrasts=None if d.get("ahead_contrasts") is None
                   else _arr(d["ahead_contrasts"]).reshape(-1, len(d["weights"][0])),
                   **optional)


def _finite_or_none(x: float) -> float | None:
    """A number for JSON: NaN (not measured) as ``None`` (PostgreSQL's JSON has no NaN)."""
    return float(x) if np.isfinite(x) else None


def _float_or_nan(x: float | None) -> float:
    return float("nan") if x is None else float(x)


#: the provenance of a posterior's draws (:attr:`Posterior.provenance`)
Provenance = Literal["prior", "sampled", "reweighted"]
PROVENANCES: tuple[Provenance, ...] = ("prior", "sampled", "reweighted")
#: the shape :meth:`Posterior.to_dict` writes; :meth:`Posterior.from_dict` also reads the flat
#: shape written before it (format 1: no ``"format"`` key, the engine's state in top-level keys)
POSTERIOR_FORMAT = 2


@dataclass(frozen=True)
class HMCEngineState:
    """What the HMC engine (:mod:`core.posterior`) continues from.

    - ``chain_positions (C, A·F)``: where each of the C chains stands, in the sampler's rotated
      coordinates η = H θ (H the Helmert basis over actions, flattened)
    - ``step_size``: the leapfrog step size adapted by the last run
    - ``inv_mass``: its inverse mass matrix, diagonal ``(A·F,)`` or dense ``(A·F, A·F)``
    """

    chain_positions: np.ndarray
    step_size: float
    inv_mass: np.ndarray

    ENGINE: ClassVar[str] = "hmc"

    def to_dict(self) -> dict[str, Any]:
        return {"engine": self.ENGINE, "chain_positions": self.chain_positions.tolist(),
                "step_size": float(self.step_size), "inv_mass": self.inv_mass.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HMCEngineState:
        return cls(_arr(d["chain_positions"]), float(d["step_size"]), _arr(d["inv_mass"]))


@dataclass(frozen=True)
class SMCEngineState:
    """What the SMC engine (:mod:`core.smc`) continues from besides the particles, which are
    the draws themselves (``Posterior.samples`` and ``Posterior.noise``, equal-weight).

    - ``step_size``: the scale of the random-walk moves in prior-whitened coordinates, adapted
      by the last update and carried to the next
    - ``answer_keys``, ``answer_log_likelihoods``: with ``LearnerConfig.smc_pseudo_marginal``,
      each particle's key of the random numbers of its rollouts for each answer that carries
      data, ``(N, D)`` uint64, and its estimate log L̂_j of that answer, ``(N, D)``, which the
      pseudo-marginal engine carries through reweighting and moves (:mod:`core.pseudo_marginal`;
      ``None``: not pseudo-marginal)
    """

    step_size: float
    answer_keys: np.ndarray | None = field(default=None, compare=False)
    answer_log_likelihoods: np.ndarray | None = field(default=None, compare=False)

    ENGINE: ClassVar[str] = "smc"

    def to_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = {"engine": self.ENGINE, "step_size": float(self.step_size)}
        if self.answer_keys is not None and self.answer_log_likelihoods is not None:
            out["answer_keys"] = np.asarray(self.answer_keys, dtype=np.uint64).tolist()
            out["answer_log_likelihoods"] = np.asarray(self.answer_log_likelihoods,
                                                       dtype=np.float64).tolist()
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> SMCEngineState:
        keys, ll = d.get("answer_keys"), d.get("answer_log_likelihoods")
        if keys is None or ll is None:
            return cls(float(d["step_size"]))
        n = len(keys)
        return cls(float(d["step_size"]), np.array(keys, dtype=np.uint64).reshape(n, -1),
                   _arr(ll).reshape(n, -1))


#: the state of one of the posterior engines (:mod:`core.engine`)
EngineState = HMCEngineState | SMCEngineState
_ENGINE_STATES: dict[str, type[HMCEngineState] | type[SMCEngineState]] = {
    HMCEngineState.ENGINE: HMCEngineState, SMCEngineState.ENGINE: SMCEngineState}

#: keys of format 1 that were control data in ``diagnostics``, now fields of :class:`Posterior`
_LEGACY_CONTROL_KEYS = ("n_answers", "warm_start", "reweighted_from")


@dataclass(frozen=True)
class Posterior:
    """A set of posterior draws, where they come from, and what the engine needs to continue.

    - ``samples (M, A, F)``: all kept draws (HMC: chains × draws per chain; SMC: its
      particles), ``log_post (M,)`` their estimated log posterior (up to a constant; see
      :func:`core.posterior.update_posterior`)
    - ``state``: the engine's own state (:class:`HMCEngineState` or :class:`SMCEngineState`)
    - ``n_answers``: the answers (skips included) the draws are conditioned on
    - ``provenance``: ``"prior"`` (draws from the prior, ``n_answers`` 0), ``"sampled"`` (an
      engine's update) or ``"reweighted"`` (:func:`core.posterior.reweight_posterior`, the
      provisional stand-in; its ``state`` is its base's, never continued from); ``based_on``
      the ``n_answers`` of the posterior it was warm-started or reweighted from (0 for the prior)
    - ``diagnostics``: what a report shows, never read by the learner: acceptance, ess,
      seconds and each engine's own (HMC: divergences; SMC: weight_ess, unique, the inferred
      noise's quantiles; reweighted: weight_ess)
    - ``search (E, A, F)`` or ``None``: the elites of the SMC engine's search for the mode
      (:func:`core.smc.search_mode`); their mean is then the reported policy
    - ``noise (M,)`` or ``None``: each draw's response noise c when the learner infers it
      (``LearnerConfig.noise_log_sd`` > 0); ``None``: c = ``LearnerConfig.learner_sigma_r``
    - ``log_evidence``: the SMC engine's estimate of log P(answers | the paper's model), the sum
      over its updates of the log mean reweighting weight (``None`` from HMC)
    - ``outcome``: the outcome response model's posterior and plans
      (:class:`core.outcome.RewardPosterior`) when the learner keeps it
      (``LearnerConfig.outcome_prior`` > 0), and ``outcome_log_odds`` the posterior log odds
      that the person judges by outcomes rather than by a target policy (:mod:`core.mixture`)
    """

    samples: np.ndarray
    log_post: np.ndarray
    state: EngineState
    n_answers: int
    provenance: Provenance
    based_on: int
    diagnostics: dict[str, float] = field(default_factory=dict)
    search: np.ndarray | None = None
    noise: np.ndarray | None = None
    log_evidence: float | None = None
    outcome: RewardPosterior | None = None
    outcome_log_odds: float | None = None

    def __post_init__(self) -> None:
        if self.provenance not in PROVENANCES:
            raise ValueError(f"Posterior.provenance must be one of {PROVENANCES}, got "
                             f"{self.provenance!r}")
        if not 0 <= self.based_on <= self.n_answers or \
                (self.provenance == "prior" and self.n_answers != 0):
            raise ValueError(f"inconsistent provenance: {self.provenance} after "
                             f"{self.n_answers} answers based on {self.based_on}")
        if not isinstance(self.state, HMCEngineState | SMCEngineState):
            raise TypeError(f"Posterior.state must be an engine state, got {type(self.state)}")

    @property
    def outcome_probability(self) -> float:
        """The posterior probability that the person judges by outcomes (0 without the
        outcome model)."""
        if self.outcome is None or self.outcome_log_odds is None:
            return 0.0
        return float(1.0 / (1.0 + np.exp(-self.outcome_log_odds)))

    @property
    def judges_by_outcomes(self) -> bool:
        """Whether the outcome model is the more probable one (its policy is then reported)."""
        return self.outcome is not None and self.outcome.policy is not None and \
            (self.outcome_log_odds or 0.0) > 0.0

    def response_noise(self, config: LearnerConfig) -> np.ndarray | float:
        """c of every draw ``(M,)`` when inferred, else the config's fixed ``learner_sigma_r``."""
        return config.learner_sigma_r if self.noise is None else self.noise

    def typical_noise(self, config: LearnerConfig) -> float:
        """One c for what needs one (QBD's threshold, the mode search): the draws' median."""
        return config.learner_sigma_r if self.noise is None else float(np.median(self.noise))

    @property
    def map_theta(self) -> np.ndarray:
        """The reported policy ``(A, F)``: the policy planned for the outcome model's reward
        when that model is the more probable one (:attr:`judges_by_outcomes`); else the mean of
        the mode search's elites when there is a search, else the draw with the highest log
        posterior (the paper's policy choice)."""
        if self.judges_by_outcomes:
            assert self.outcome is not None and self.outcome.policy is not None
            return self.outcome.policy
        if self.search is not None:
            return self.search.mean(axis=0)
        return self.samples[int(np.argmax(self.log_post))]

    @property
    def mean_theta(self) -> np.ndarray:
        """The posterior mean of θ, ``(A, F)`` (offered besides the MAP draw)."""
        return self.samples.mean(axis=0)

    def to_dict(self) -> dict[str, Any]:
        """JSON-able values in format :data:`POSTERIOR_FORMAT`; :meth:`from_dict` restores the
        posterior exactly."""
        return {
            "format": POSTERIOR_FORMAT,
            "samples": self.samples.tolist(),
            "log_post": self.log_post.tolist(),
            "n_answers": int(self.n_answers),
            "provenance": self.provenance,
            "based_on": int(self.based_on),
            "state": self.state.to_dict(),
            "diagnostics": dict(self.diagnostics),
            **({} if self.search is None else {"search": self.search.tolist()}),
            **({} if self.noise is None else {"noise": self.noise.tolist()}),
            **({} if self.log_evidence is None else {"log_evidence": self.log_evidence}),
            **({} if self.outcome is None else {"outcome": self.outcome.to_dict()}),
            **({} if self.outcome_log_odds is None else
               {"outcome_log_odds": self.outcome_log_odds}),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Posterior:
        """The posterior of :meth:`to_dict`'s values, in this format or in format 1 (what the
        database stores from before it: see :func:`_format_1_fields`)."""
        if "state" in d:
            state_dict = d["state"]
            state: EngineState = _ENGINE_STATES[state_dict["engine"]].from_dict(state_dict)
            fields_ = dict(n_answers=int(d["n_answers"]), provenance=d["provenance"],
                           based_on=int(d["based_on"]), diagnostics=dict(d["diagnostics"]))
        else:
            state, fields_ = _format_1_fields(d)
        return cls(
            samples=_arr(d["samples"]), log_post=_arr(d["log_post"]), state=state, **fields_,
            search=None if d.get("search") is None else _arr(d["search"]),
            noise=None if d.get("noise") is None else _arr(d["noise"]),
            log_evidence=None if d.get("log_evidence") is None else float(d["log_evidence"]),
            outcome=None if d.get("outcome") is None else RewardPosterior.from_dict(d["outcome"]),
            outcome_log_odds=None if d.get("outcome_log_odds") is None
            else float(d["outcome_log_odds"]))


def _format_1_fields(d: dict[str, Any]) -> tuple[EngineState, dict[str, Any]]:
    """The engine state and the control fields of a posterior stored in format 1: flat keys
    ``chain_positions``, ``step_size``, ``inv_mass``, and ``n_answers``, ``warm_start``,
    ``reweighted_from`` inside ``diagnostics``.

    Which engine wrote it: the SMC engine's prior and updates carry ``log_evidence`` (HMC's
    never do), and every SMC posterior but the prior stored as ``inv_mass`` exactly the
    variances of its ``chain_positions`` (its whitened particles; HMC's is the prior's variance
    or a dense matrix). Those two arrays of the SMC engine were never read back: dropped, with
    its ``divergences`` (always 0).
    """
    diagnostics = dict(d.get("diagnostics", {}))
    control = {k: diagnostics.pop(k) for k in _LEGACY_CONTROL_KEYS if k in diagnostics}
    n_answers = int(control.get("n_answers", 0))
    positions, inv_mass = _arr(d["chain_positions"]), _arr(d["inv_mass"])
    smc = d.get("log_evidence") is not None or "unique" in diagnostics or (
        inv_mass.ndim == 1 and positions.ndim == 2 and inv_mass.shape == positions.shape[1:]
        and np.array_equal(inv_mass, positions.var(axis=0)))
    state: EngineState
    if smc:
        state = SMCEngineState(float(d["step_size"]))
        diagnostics.pop("divergences", None)
    else:
        state = HMCEngineState(positions, float(d["step_size"]), inv_mass)
    provenance: Provenance
    if "reweighted_from" in control:
        provenance, based_on = "reweighted", int(control["reweighted_from"])
    elif n_answers == 0:
        provenance, based_on = "prior", 0
    else:  # every update wrote its warm start (else the usual one, the answer before)
        provenance, based_on = "sampled", int(control.get("warm_start", n_answers - 1))
    return state, dict(n_answers=n_answers, provenance=provenance, based_on=based_on,
                       diagnostics=diagnostics)

"""Does a sampler that needs no importance weights make Bicycle learn?

    python scripts/bicycle_sampler_probe.py --selector random --answers 30 --seed 0 [--raw-features]

The committed sampler follows an importance-sampling surrogate, which collapses over Bicycle's
K = 300 steps (``scripts/bicycle_likelihood_check.py``). This probe replaces it, for Bicycle
only and outside ``core``, by elliptical slice sampling (Murray, Adams & MacKay 2010), which
needs only the Gaussian prior and likelihood values: here plain Monte Carlo,
:func:`core.likelihood.monte_carlo_log_likelihood` with ``--rollouts`` fresh rollouts of each
chain's own θ per query, so no weights can degenerate. Within one slice update every evaluation
uses the same random numbers (common random numbers: the same seed and batch shape give the same
uniforms), which makes the estimate a fixed function for that update, and the update exact for
it; the chains' own values are re-estimated at the start of each update.

Features are divided by their size at the edge of P̂0's box (as ``--box-features`` of the
likelihood check; θ*'s largest weight 6.3 instead of 300), unless ``--raw-features``. After each
answer it runs ``--sweeps`` updates of ``--chains`` chains, keeps their positions as the
posterior's draws (which the selectors use), and reports every ``--every`` answers: the largest
and median log posterior of the draws (a draw that fits every answer scores about its log
prior, −|θ|²/4 ≈ −50), and how long the MAP draw balances from upright (median of 16 runs of
3000 steps; uniform random: about 107).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bicycle_likelihood_check import _Variant  # noqa: E402

from core.learner import AutomatedExpert, LearnerConfig, prior_posterior, select_query  # noqa: E402
from core.likelihood import choice_targets, log_prior, monte_carlo_log_likelihood  # noqa: E402
from core.model import Posterior  # noqa: E402
from core.rollout import rollout  # noqa: E402


def slice_update(x, log_lik, sd, rng, max_evals=30):
    """One elliptical slice update of every chain ``x (C, A, F)`` under the prior N(0, sd²) and
    ``log_lik(thetas, seed) -> (C,)``; returns the new positions and the evaluations used."""
    C = len(x)
    seed = int(rng.integers(2**63))
    threshold = log_lik(x, seed) + np.log(rng.random(C))
    nu = sd * rng.standard_normal(x.shape)
    angle = rng.uniform(0.0, 2.0 * np.pi, C)
    lo, hi = angle - 2.0 * np.pi, angle.copy()
    new, done, evals = x.copy(), np.zeros(C, dtype=bool), 0
    while not done.all() and evals < max_evals:
        prop = x * np.cos(angle)[:, None, None] + nu * np.sin(angle)[:, None, None]
        ok = (log_lik(prop, seed) > threshold) & ~done
        evals += 1
        new[ok], done = prop[ok], done | ok
        lo = np.where(~done & (angle < 0), angle, lo)
        hi = np.where(~done & (angle >= 0), angle, hi)
        angle = np.where(done, angle, rng.uniform(lo, hi))
    return new, evals


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--selector", choices=("random", "qbd", "ebc"), default="random")
    p.add_argument("--answers", type=int, default=30)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--chains", type=int, default=8)
    p.add_argument("--sweeps", type=int, default=5)
    p.add_argument("--rollouts", type=int, default=4)
    p.add_argument("--every", type=int, default=3)
    p.add_argument("--raw-features", action="store_true")
    args = p.parse_args(argv)
    for name in ("answers", "chains", "sweeps", "rollouts", "every"):
        if getattr(args, name) < 1:
            p.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    dom = _Variant(not args.raw_features, 1.0)
    cfg = LearnerConfig.for_domain(dom, n_chains=args.chains)
    rng = np.random.default_rng(args.seed)
    post = prior_posterior(dom, cfg, rng)
    expert = AutomatedExpert(dom, cfg)
    sd = np.sqrt(cfg.prior_sigma2)
    x = post.samples[-args.chains:]
    queries, choices = [], []
    print(f"Bicycle, {args.selector}, seed {args.seed}, {'raw' if args.raw_features else 'box'} "
          f"features; elliptical slice sampling on plain Monte Carlo ({args.rollouts} rollouts)")
    print("answers  seconds  evaluations  max log post  median log post  MAP balances (steps)")
    for i in range(1, args.answers + 1):
        query = select_query(dom, cfg, args.selector, post, rng)
        queries.append(query)
        choices.append(expert.answer(query, rng))
        keep, y = choice_targets(choices)
        used = [queries[k] for k in keep]

        def log_lik(thetas, seed, used=used, y=y):
            return monte_carlo_log_likelihood(dom, thetas, used, y, args.rollouts, cfg.sigma_r,
                                              np.random.default_rng(seed), cfg.scale(dom))

        t0, draws, evals = time.perf_counter(), [], 0
        for _ in range(args.sweeps):
            x, e = slice_update(x, log_lik, sd, rng)
            draws.append(x)
            evals += e
        draws = np.concatenate(draws)
        lp = log_prior(draws.reshape(len(draws), -1), cfg.prior_mu, cfg.prior_sigma2)[0]
        lp = lp + log_lik(draws, int(rng.integers(2**63)))
        post = Posterior(draws, lp, post.state, n_answers=i, provenance="sampled",
                         based_on=post.n_answers)
        seconds = time.perf_counter() - t0
        if i % args.every == 0 or i == 1:
            r = rollout(dom, post.map_theta, np.zeros((1, 5)), 16, 3000, np.random.default_rng(1))
            balance = np.median(r.alive[0, 0].sum(axis=1))
            print(f"{i:7d}  {seconds:7.1f}  {evals:11d}  {lp.max():12.1f}  {np.median(lp):15.1f}"
                  f"  {balance:20.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How good is the MAP draw the learner reports, against two other ways of picking a policy?

    python scripts/map_choice_check.py --domain acrobot --selector random --runs 0,1,2 --queries 20

For each run (seed = run, as ``tpq experiment --seed 0``) the session is replayed with the
automated expert up to ``--queries`` answers, and three policies of posterior n are evaluated on
the same 20 episodes:

- the MAP draw: highest log posterior under the sampler's own frozen surrogate (what tpq reports);
- the validated MAP: highest log posterior under an independent surrogate (other reference
  draws, fresh rollouts), which the sampler could not have fitted its noise to;
- the posterior mean θ.

The gap between the first two measures how much the MAP choice rewards draws that merely fit the
sampler's rollouts (a winner's curse over the draws).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.experiment import reference_returns  # noqa: E402
from core.domains import DOMAIN_NAMES, get_domain  # noqa: E402
from core.learner import SELECTOR_NAMES, AutomatedExpert, LearnerConfig  # noqa: E402
from core.likelihood import ISLikelihood, choice_targets, log_prior  # noqa: E402
from core.protocol import automated_session  # noqa: E402
from core.rollout import episode_returns  # noqa: E402


def check(domain_name: str, selector: str, run: int, n_queries: int) -> tuple[float, float, float]:
    """Mean returns of (MAP, validated MAP, posterior mean) after ``n_queries`` answers."""
    domain = get_domain(domain_name)
    config = LearnerConfig.for_domain(domain)
    expert = AutomatedExpert(domain, config, "probit")
    queries, choices = [], []
    for n, posterior_n, query, choice in automated_session(domain, config, selector, run,
                                                           n_queries, expert):
        if n == n_queries:
            posterior = posterior_n
            break
        queries.append(query)
        choices.append(choice)
    draws = posterior.samples
    keep, y = choice_targets(choices)
    rng = np.random.default_rng([run, 99])
    refs = draws[rng.choice(len(draws), config.n_references, replace=False)]
    fresh = ISLikelihood(domain, [queries[i] for i in keep], y, refs,
                         config.n_rollouts_per_reference, config.sigma_r, rng, config.scale(domain))
    log_lik, _ = fresh(draws)
    log_pri, _ = log_prior(draws.reshape(len(draws), -1), config.prior_mu, config.prior_sigma2)
    picks = np.stack([posterior.map_theta, draws[np.argmax(log_lik + log_pri)], draws.mean(axis=0)])
    returns = episode_returns(domain, picks, 20, np.random.default_rng([run, 7])).mean(axis=1)
    return float(returns[0]), float(returns[1]), float(returns[2])


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", choices=DOMAIN_NAMES, default="acrobot")
    p.add_argument("--selector", choices=SELECTOR_NAMES, default="random")
    p.add_argument("--runs", default="0,1,2", help="comma-separated run numbers (seeds)")
    p.add_argument("--queries", type=int, default=20)
    args = p.parse_args(argv)
    try:
        runs = [int(r) for r in args.runs.split(",")]
    except ValueError:
        p.error(f"--runs must be comma-separated integers, got {args.runs!r}")
    if args.queries < 1 or any(r < 0 for r in runs):
        p.error("--queries must be >= 1 and runs >= 0")
    ref = reference_returns(args.domain, 0)
    print(f"{'run':>4} {'MAP':>10} {'validated':>10} {'mean':>10}   ({args.domain}, "
          f"{args.selector}, {args.queries} answers; mean return of 20 episodes)")
    scores = []
    for run in runs:
        returns = check(args.domain, args.selector, run, args.queries)
        scores.append([(r - ref["uniform"]) / (ref["target"] - ref["uniform"]) for r in returns])
        print(f"{run:>4} " + " ".join(f"{r:>10.1f}" for r in returns), flush=True)
    mean, se = np.mean(scores, axis=0), np.std(scores, axis=0, ddof=1) / np.sqrt(len(scores)) \
        if len(scores) > 1 else np.zeros(3)
    print("normalised score, mean ± se: " + ", ".join(
        f"{k} {m:.2f} ± {e:.2f}" for k, m, e in zip(("MAP", "validated", "mean"), mean, se, strict=True)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

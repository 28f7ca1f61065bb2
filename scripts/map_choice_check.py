"""How good is the MAP draw, chosen two ways, against the posterior mean?

    python scripts/map_choice_check.py --domain acrobot --selector random --runs 0,1,2 --queries 20

For each run (seed = run, as ``tpq experiment --seed 0``) the session is replayed with the
automated expert up to ``--queries`` answers, and three policies of posterior n are evaluated on
the same 20 episodes:

- "sampler": the draw with the highest log posterior under the sampler's own frozen surrogate
  (what tpq reports with ``independent_map=false``);
- "independent": the draw highest under an independent surrogate
  (:func:`core.posterior.held_out_log_posterior`: other reference draws, fresh rollouts), which
  the sampler could not have fitted its noise to; tpq reports this choice by default (with
  another stream, so the draw can differ from the one ``tpq experiment`` evaluates);
- "mean": the posterior mean θ.

The gap between the first two measures how much the sampler's choice rewards draws that merely
fit the sampler's rollouts (a winner's curse over the draws). Choosing either way changes no query
and no posterior, so the sessions are the same as the experiment's.

With ``--all-draws`` every draw of posterior n is evaluated on the same episodes too, and each run
also reports the best and the median draw's score and the correlation, over the draws, between
the independent log posterior and the return: how much any choice among these draws could gain.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.commands._args import domain_name  # noqa: E402
from app.domains import get_domain  # noqa: E402
from app.experiments.references import reference_returns  # noqa: E402
from core.learner import SELECTOR_NAMES, AutomatedExpert, LearnerConfig  # noqa: E402
from core.likelihood import choice_targets  # noqa: E402
from core.posterior import held_out_log_posterior  # noqa: E402
from core.protocol import automated_session  # noqa: E402
from core.rollout import episode_returns  # noqa: E402


def check(domain_name: str, selector: str, run: int, n_queries: int,
          all_draws: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean returns ``(3,)`` of (sampler's MAP, independent MAP, posterior mean) after
    ``n_queries`` answers; with ``all_draws`` also every draw's ``(M,)`` and its independent log
    posterior ``(M,)`` (else empty)."""
    domain = get_domain(domain_name)
    config = LearnerConfig.for_domain(domain, independent_map=False)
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
    independent = held_out_log_posterior(domain, config, [queries[i] for i in keep], y, draws,
                                         np.random.default_rng([run, 99]))
    picks = np.stack([posterior.map_theta, draws[np.argmax(independent)], draws.mean(axis=0)])
    if all_draws:
        picks = np.concatenate([picks, draws])
    returns = episode_returns(domain, picks, 20, np.random.default_rng([run, 7])).mean(axis=1)
    if not all_draws:
        return returns, np.empty(0), np.empty(0)
    return returns[:3], returns[3:], independent


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=domain_name, default="acrobot")
    p.add_argument("--selector", choices=SELECTOR_NAMES, default="random")
    p.add_argument("--runs", default="0,1,2", help="comma-separated run numbers (seeds)")
    p.add_argument("--queries", type=int, default=20)
    p.add_argument("--all-draws", action="store_true",
                   help="also evaluate every draw: best, median, corr(log posterior, return)")
    args = p.parse_args(argv)
    try:
        runs = [int(r) for r in args.runs.split(",")]
    except ValueError:
        p.error(f"--runs must be comma-separated integers, got {args.runs!r}")
    if args.queries < 1 or any(r < 0 for r in runs):
        p.error("--queries must be >= 1 and runs >= 0")
    ref = reference_returns(args.domain, 0)
    print(f"{'run':>4} {'sampler':>10} {'independent':>11} {'mean':>10}   ({args.domain}, "
          f"{args.selector}, {args.queries} answers; mean return of 20 episodes)")

    def score(r: np.ndarray) -> np.ndarray:
        return (r - ref["uniform"]) / (ref["target"] - ref["uniform"])

    scores, spread = [], []
    for run in runs:
        returns, each, log_post = check(args.domain, args.selector, run, args.queries,
                                        args.all_draws)
        scores.append(score(returns))
        line = f"{run:>4} {returns[0]:>10.1f} {returns[1]:>11.1f} {returns[2]:>10.1f}"
        if args.all_draws:
            s = score(each)
            spread.append([s.max(), np.median(s), np.corrcoef(log_post, each)[0, 1]])
            line += (f"   draws' score: best {s.max():.3f}, median {np.median(s):.3f}; "
                     f"corr(log posterior, return) {spread[-1][2]:+.2f}")
        print(line, flush=True)
    mean, se = np.mean(scores, axis=0), np.std(scores, axis=0, ddof=1) / np.sqrt(len(scores)) \
        if len(scores) > 1 else np.zeros(3)
    print("normalised score, mean ± se: " + ", ".join(
        f"{k} {m:.2f} ± {e:.2f}" for k, m, e in zip(("sampler", "independent", "mean"), mean, se, strict=True)))
    if spread:
        best, median, corr = np.mean(spread, axis=0)
        print(f"draws, mean over runs: best {best:.3f}, median {median:.3f}, "
              f"corr(log posterior, return) {corr:+.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

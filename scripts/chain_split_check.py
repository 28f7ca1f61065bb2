"""Resample time and ESS for other splits of the sampler's work into chains and transitions.

    python scripts/chain_split_check.py --domain cart_pole --answers 50 16,6,10 32,2,4 64,1,4

Each ``C,W,S`` (chains, warm-up transitions, kept transitions) builds its own QBD session of
``--answers − 1`` answers with those settings (so step size and mass matrix are adapted as in a
running session), then times three warm-started resamples after the last answer, as
``tpq bench posterior`` does, and prints the median time, the ESS and the acceptance.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.domains import DOMAIN_NAMES, get_domain  # noqa: E402
from core.learner import AutomatedExpert, LearnerConfig, update_posterior  # noqa: E402
from core.protocol import automated_session  # noqa: E402


def measure(name: str, n_answers: int, chains: int, warmup: int, kept: int) -> tuple[float, float, float]:
    """(median resample seconds, ESS, acceptance) of three resamples after ``n_answers``."""
    domain = get_domain(name)
    config = LearnerConfig.for_domain(domain, n_chains=chains, n_warmup=warmup, n_samples=kept)
    expert = AutomatedExpert(domain, config)
    queries, choices = [], []
    for n, posterior, query, choice in automated_session(domain, config, "qbd", 0, n_answers, expert):
        queries.append(query)
        choices.append(choice)
        if n == n_answers - 1:
            previous = posterior  # posterior n_answers − 1, and the n_answers-th answered query
            break
    times, ess, acc = [], [], []
    for r in range(3):
        t0 = time.perf_counter()
        new = update_posterior(domain, config, queries, choices, previous, np.random.default_rng([0, r]))
        times.append(time.perf_counter() - t0)
        ess.append(new.diagnostics["ess"])
        acc.append(new.diagnostics["acceptance"])
    return float(np.median(times)), float(np.median(ess)), float(np.median(acc))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", choices=DOMAIN_NAMES, default="cart_pole")
    p.add_argument("--answers", type=int, default=50)
    p.add_argument("splits", nargs="+", help="C,W,S: chains, warm-up and kept transitions")
    args = p.parse_args(argv)
    if args.answers < 2:
        p.error(f"--answers must be >= 2, got {args.answers}")
    splits = []
    for spec in args.splits:
        try:
            c, w, s = (int(x) for x in spec.split(","))
        except ValueError:
            p.error(f"a split is C,W,S (three integers), got {spec!r}")
        if c < 1 or w < 0 or s < 1:
            p.error(f"need C >= 1, W >= 0, S >= 1, got {spec!r}")
        splits.append((c, w, s))
    print(f"{args.domain}, resample after answer {args.answers}: chains x (warm-up + kept)")
    for c, w, s in splits:
        t, e, a = measure(args.domain, args.answers, c, w, s)
        print(f"  {c:3d} x ({w} + {s:2d})   {t:6.2f} s   ESS {e:6.1f}   acceptance {a:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Resample time and ESS for other splits of the sampler's work into chains and transitions.

    python scripts/chain_split_check.py --domain cart_pole --answers 50 16,6,10 32,2,4 64,1,4

Each ``C,W,S`` (chains, warm-up transitions, kept transitions) builds its own QBD session of
``--answers − 1`` answers with those settings (so step size and mass matrix are adapted as in a
running session), then times three warm-started resamples after the last answer with
:func:`app.experiments.bench_learner.time_resample`, as ``tpq bench posterior`` does (seed 0), and prints
the median time, the ESS and the acceptance.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.commands._args import domain_name  # noqa: E402
from app.experiments.bench_learner import time_resample  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=domain_name, default="cart_pole")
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
        r = time_resample(args.domain, args.answers, 3, 0, n_chains=c, n_warmup=w, n_samples=s)
        print(f"  {c:3d} x ({w} + {s:2d})   {r['resample_s']:6.2f} s   ESS {r['ess']:6.1f}   "
              f"acceptance {r['acceptance']:.2f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

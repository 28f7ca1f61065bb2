"""State-steps per second of the pymunk-built domains against their closed-form twins.

Usage: python scripts/bench_pymunk_domains.py [--n 10000] [--reps 3]

For each built-in domain simulated another way (``Domain.variant_of``: the pymunk ones), and the
domain it is a variant of: the first call at batch size n (which builds the pymunk Space) and
the mean of ``reps`` later calls (which reuse it), from P0 states with random actions.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.domains import get_domain
from core.domains import BUILTIN_DOMAINS


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=10_000, help="batch size")
    parser.add_argument("--reps", type=int, default=3, help="timed calls after the first")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    variants = [(get_domain(n).variant_of, n) for n in BUILTIN_DOMAINS]
    for name in [n for base, variant in variants if base for n in (base, variant)]:
        d = get_domain(name)
        s = d.sample_start(args.n, rng)
        a = rng.integers(0, d.n_actions, args.n)
        t0 = time.perf_counter()
        d.step(s, a, rng)
        first = time.perf_counter() - t0
        t0 = time.perf_counter()
        for _ in range(args.reps):
            d.step(s, a, rng)
        later = (time.perf_counter() - t0) / args.reps
        print(
            f"{name:18s} n={args.n}: first call {first * 1e3:8.1f} ms, later calls "
            f"{later * 1e3:8.1f} ms = {args.n / later:12,.0f} state-steps/s"
        )


if __name__ == "__main__":
    main()

"""Which answers did the `mistake` expert flip, and how decisive were the queries it flipped?

    python scripts/mistake_trace.py --domain mountain_car,cart_pole --selectors ebc,bald \
        --runs 0-19 --queries 50

Each run (seed = run, as ``tpq experiment --seed 0 --noise mistake``) is that experiment's
session, query for query. For every answer the trace records whether it was flipped (the
`mistake` expert's answer against the `noiseless` one from the same expert stream: both
estimate the same d(ξ_A, θ*), d(ξ_B, θ*), then one flips with probability 0.1) and
|z| = |f*| / σ_r of the query under θ*, the expert's own view of how far apart the two runs
are. Printed per domain and selector: the median |z| of all queries and of the flipped ones,
and per run the flips, their |z|, and the experiment's score at 50 queries when its folder is
given (``--scores DIR`` with ``DIR/runs/<domain>/<selector>-<run>.csv``, several allowed).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.commands._args import run_range  # noqa: E402
from app.commands.experiment import parse_domains  # noqa: E402
from app.domains import get_domain  # noqa: E402
from core.learner import AutomatedExpert, LearnerConfig  # noqa: E402
from core.protocol import automated_session, expert_choice  # noqa: E402
from core.seeding import session_rng  # noqa: E402


def trace(domain_name: str, selector: str, run: int, queries: int) -> list[tuple[bool, float]]:
    """(flipped, |f*| / σ_r) of each of the session's ``queries`` answers."""
    domain = get_domain(domain_name)
    config = LearnerConfig.for_domain(domain)
    erring = AutomatedExpert(domain, config, "mistake")
    honest = AutomatedExpert(domain, config, "noiseless")
    out = []
    for n, _, query, choice in automated_session(domain, config, selector, run, queries, erring):
        if query is None:
            break
        d_a, d_b = honest.distances(query, session_rng(run, n, "expert"))
        out.append((choice != expert_choice(honest, query, run, n),
                    abs(d_b - d_a) / config.sigma_r))
    return out


def score_at(dirs: list[Path], domain: str, selector: str, run: int, n: int) -> float | None:
    for d in dirs:
        path = d / "runs" / domain / f"{selector}-{run}.csv"
        if path.exists():
            with open(path, newline="") as f:
                for row in csv.reader(f):
                    if int(row[3]) == n:
                        return float(row[5])
    return None


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=parse_domains, required=True)
    p.add_argument("--selectors", default="ebc,bald")
    p.add_argument("--runs", type=run_range, default=run_range("0-19"), help="e.g. 0-19")
    p.add_argument("--queries", type=int, default=50)
    p.add_argument("--scores", type=Path, action="append", default=[],
                   help="an experiment folder of the same seeds with --noise mistake")
    args = p.parse_args()
    for d in args.domain:
        for sel in args.selectors.split(","):
            traces = {r: trace(d, sel, r, args.queries) for r in args.runs}
            z_all = np.array([z for t in traces.values() for _, z in t])
            z_flip = np.array([z for t in traces.values() for f, z in t if f])
            print(f"## {d}, {sel}: median |z| {np.median(z_all):.2f} over all answers, "
                  f"{np.median(z_flip):.2f} over the {len(z_flip)} flipped; "
                  f"share with |z| > 3: {np.mean(z_all > 3):.2f} / {np.mean(z_flip > 3):.2f}")
            for r, t in traces.items():
                flips = [(i, z) for i, (f, z) in enumerate(t) if f]
                s = score_at(args.scores, d, sel, r, args.queries)
                cells = ", ".join(f"{i}:{z:.1f}" for i, z in flips)
                print(f"run {r:2d}  score {'' if s is None else f'{s:5.2f}'}  "
                      f"{len(flips)} flips (answer:|z|) {cells}", flush=True)


if __name__ == "__main__":
    main()

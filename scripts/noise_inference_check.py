"""What response noise does the learner infer, against the one the automated expert used?

    python scripts/noise_inference_check.py --domain mountain_car --runs 0-9 --queries 50 \
        --noise probit:0.5,probit,probit:3,noiseless,mistake,mistake:0.2,equal,skip \
        --set noise_log_sd=1

Each run (seed = run, as ``tpq experiment --seed 0``) is the same session as that experiment's
with ``--selector`` (default EBC) and the learner settings of ``--set``; the learner must infer
its noise (``noise_log_sd`` > 0). Printed per preset: the inferred c (the posterior median,
``GET /policy``'s ``diagnostics.noise.median``) after 10, 25 and ``--queries`` answers, median
over the runs, with the smallest and largest run. The expert's own σ_r is the preset's
(``probit:σ``; the others answer noiselessly from f*, then flip, say "equal" or skip).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.commands._args import expert_noises, learner_setting, run_range  # noqa: E402
from app.commands.experiment import parse_domains  # noqa: E402
from app.domains import get_domain  # noqa: E402
from core.learner import SELECTOR_NAMES, AutomatedExpert, LearnerConfig  # noqa: E402
from core.protocol import automated_session  # noqa: E402


def inferred(domain_name: str, noise: str, run: int, queries: int, selector: str,
             settings: dict) -> dict[int, float]:
    """The inferred noise's median after 10, 25 and ``queries`` answers of one run."""
    domain = get_domain(domain_name)
    config = LearnerConfig.for_domain(domain, **settings)
    if not config.infers_noise:
        raise SystemExit("the learner must infer its noise: pass --set noise_log_sd=1 (or > 0)")
    expert = AutomatedExpert(domain, config, noise)
    at = {10, 25, queries}
    return {n: post.diagnostics["noise_median"]
            for n, post, _, _ in automated_session(domain, config, selector, run, queries, expert)
            if n in at}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=parse_domains, required=True)
    p.add_argument("--noise", type=expert_noises, required=True)
    p.add_argument("--runs", type=run_range, default=run_range("0-9"), help="e.g. 0-9")
    p.add_argument("--queries", type=int, default=50)
    p.add_argument("--selector", choices=SELECTOR_NAMES, default="ebc")
    p.add_argument("--set", dest="settings", action="append", type=learner_setting, default=[])
    args = p.parse_args()
    settings = dict(args.settings)
    cols = sorted({10, 25, args.queries})
    print("| domain | expert | " + " | ".join(f"c after {n} q" for n in cols) + " |")
    print("|---|---|" + "---|" * len(cols))
    for d in args.domain:
        for noise in args.noise:
            got = [inferred(d, noise, r, args.queries, args.selector, settings) for r in args.runs]
            cells = []
            for n in cols:
                v = np.array([g[n] for g in got])
                cells.append(f"{np.median(v):.2f} ({v.min():.2f}–{v.max():.2f})")
            print(f"| {d} | {noise} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()

"""``tpq calibrate``: is the learner's posterior calibrated? Simulation-based calibration.

    tpq calibrate --domain cart_pole --selector ebc --answers 30 --replicates 40 --seed 0 \\
        --out runs/sbc-cart_pole-ebc --jobs 2

Replicate r draws the true θ from the learner's prior, lets an automated expert with that target
answer ``--answers`` queries of a normal session (seed + r, as ``tpq run``), and ranks every
identified coordinate (θ_a − θ_0) of the truth among the final posterior's draws. Writes
DIR/ranks.csv, DIR/summary.json and DIR/ranks.png (the pooled rank histogram) and prints the
coverage of the draws' central 50 % and 90 % intervals in one line; a calibrated posterior
covers 0.50 and 0.90 and has uniform ranks (docs/results.md, "Is the posterior calibrated?").
A half-done DIR is resumed, and more ``--replicates`` extend a finished one; the same seed
gives the same files. ``--set NAME=VALUE`` overrides
a ``LearnerConfig`` field for the learner and the expert, as in ``tpq experiment``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands._args import (
    domain_name,
    learner_setting,
    non_negative_int,
    positive_int,
    session_body,
)

__all__ = ["register", "run"]


def run(args: argparse.Namespace) -> int:
    from app.experiments.calibration import CalibrationSpec, run_calibration, summary_line

    settings = dict(args.settings)
    # refuse a bad setting before any work, naming it
    session_body(domain=args.domain, expert="automated", max_queries=args.answers,
                 settings=settings)
    spec = CalibrationSpec(args.domain, args.selector, args.answers, args.replicates, args.seed,
                           args.model, settings)
    summary = run_calibration(Path(args.out), spec, jobs=args.jobs,
                              progress=not args.no_progress, bins=args.bins)
    print(summary_line(summary))
    print(f"wrote {Path(args.out) / 'ranks.csv'}, summary.json and ranks.png")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    from app.experiments.calibration import CALIBRATION_MODELS
    from core.selector_registry import SELECTORS

    p = subparsers.add_parser("calibrate", help="simulation-based calibration of the posterior",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--domain", required=True, type=domain_name, metavar="NAME",
                   help="a domain of tpq domains, or gymnasium:<env id>")
    p.add_argument("--selector", required=True, choices=tuple(SELECTORS))
    p.add_argument("--answers", type=positive_int, default=30, help="answers per replicate")
    p.add_argument("--replicates", type=positive_int, default=40)
    p.add_argument("--seed", type=non_negative_int, default=0, help="replicate r uses seed + r")
    p.add_argument("--model", choices=sorted(CALIBRATION_MODELS), default="target",
                   help="the response model: " + "; ".join(
                       f"{k}: {m.description}" for k, m in sorted(CALIBRATION_MODELS.items())))
    p.add_argument("--set", dest="settings", action="append", type=learner_setting, default=[],
                   metavar="NAME=VALUE",
                   help="override a LearnerConfig field for learner and expert (repeatable)")
    p.add_argument("--bins", type=positive_int, default=None,
                   help="bins of the rank histogram (default: a divisor of draws + 1 near 10)")
    p.add_argument("--out", required=True, help="output directory (resumed if half done)")
    p.add_argument("--jobs", type=positive_int, default=1, help="parallel processes")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)

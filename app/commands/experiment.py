"""``tpq experiment``: the paper's learning curves with the automated expert, headless.

    tpq experiment --domain mountain_car --selectors random,qbd,ebc --queries 50 --runs 20 \
        --seed 0 --out runs/mc --jobs 2

    tpq experiment ... --db postgresql+psycopg://tpq@dbhost/tpq   # runs on `tpq worker`s

Writes DIR/curves.csv (domain,selector,run,n_queries,map_return,normalized_score) and
DIR/curves.png; a half-done DIR is resumed; the same seed gives the same CSV.

    tpq experiment --domain mountain_car,cart_pole --selectors ebc --noise probit,mistake:0.1,mistake:0.2 ...

runs one experiment per answer-noise preset (DIR/noise-<preset>/, the same seeds) and writes
DIR/curves.csv with a ``noise`` column and DIR/curves-<domain>.png, every arm in one figure.
``--set NAME=VALUE`` (repeatable) overrides a field of every domain's ``LearnerConfig``, as in
``tpq run``; the overrides are recorded in DIR/experiment.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.commands._args import (
    CommandFailed,
    database_errors,
    expert_noises,
    learner_setting,
    non_negative_int,
    positive_int,
    session_body,
)
from app.domains import check_domain, has_target
from app.experiments.sweep import SweepFailed, run_experiment, run_noise_sweep
from app.experiments.tasks import ExperimentSpec
from core.domains import PAPER_DOMAINS
from core.expert import NOISE_PRESETS
from core.selector_registry import SELECTORS


def parse_domains(text: str) -> tuple[str, ...]:
    names = PAPER_DOMAINS if text == "all" else tuple(t.strip() for t in text.split(","))
    for name in names:
        try:
            check_domain(name)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"{exc} (or all)") from None
        if not has_target(name):
            raise argparse.ArgumentTypeError(
                f"{name} has no target policy, and the automated expert answers by one: give it "
                "target weights (docs/domains.md, TPQ_GYMNASIUM_TARGETS)")
    return names


def parse_selectors(text: str) -> tuple[str, ...]:
    names = tuple(t.strip() for t in text.split(","))
    bad = [n for n in names if n not in SELECTORS]
    if bad or not names:
        raise argparse.ArgumentTypeError(
            f"unknown selector {bad[0] if bad else text!r}; known: {', '.join(SELECTORS)}")
    return names


def run(args: argparse.Namespace) -> int:
    queries, runs = args.queries, args.runs
    if args.quick:
        queries, runs = 20, 3
    settings = dict(args.settings)
    for domain in args.domain:  # refuse a bad setting before any work, naming it
        session_body(domain=domain, expert="automated", max_queries=queries, settings=settings)
    noises = args.noise
    spec = ExperimentSpec(args.domain, args.selectors, queries, runs, args.seed, noises[0],
                          min(args.eval_every, queries), settings)
    out = Path(args.out)

    def experiment(**kwargs) -> Path:
        if len(noises) > 1:
            return run_noise_sweep(out, spec, noises, progress=not args.no_progress, **kwargs)
        return run_experiment(out, spec, progress=not args.no_progress, **kwargs)

    if args.db is None:
        csv_path = experiment(jobs=args.jobs)
    else:
        try:
            with database_errors(args.db):
                csv_path = experiment(db=args.db)
        except SweepFailed as exc:
            raise CommandFailed(str(exc)) from None
    figures = ([csv_path.with_name(f"curves-{d}.png") for d in spec.domains] if len(noises) > 1
               else [csv_path.with_name("curves.png")])
    print(f"wrote {csv_path} and {', '.join(map(str, figures))}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("experiment", help="learning curves with the automated expert",
                              description=__doc__.splitlines()[0])
    p.add_argument("--domain", type=parse_domains, required=True,
                   help="a domain, a comma-separated list, or 'all' (the paper's four)")
    p.add_argument("--selectors", type=parse_selectors, default=tuple(SELECTORS),
                   help=f"comma-separated: {','.join(SELECTORS)} (default: all of them)")
    p.add_argument("--queries", type=positive_int, default=50)
    p.add_argument("--runs", type=positive_int, default=20)
    p.add_argument("--seed", type=non_negative_int, default=0, help="run r uses seed + r")
    p.add_argument("--out", required=True, help="output directory (resumed if half done)")
    p.add_argument("--jobs", type=positive_int, default=1, help="parallel processes")
    p.add_argument("--quick", action="store_true", help="3 runs x 20 queries")
    p.add_argument("--noise", type=expert_noises, default=("probit",), metavar="PRESET[,PRESET...]",
                   help=f"the automated expert's answer noise ({', '.join(NOISE_PRESETS)}, or "
                        "with its parameter, e.g. mistake:0.2, probit:3); several: one "
                        "experiment per preset in DIR/noise-<preset>/ and every arm in "
                        "DIR/curves.csv and one figure per domain")
    p.add_argument("--eval-every", type=positive_int, default=5,
                   help="evaluate the MAP policy every this many queries")
    p.add_argument("--set", dest="settings", action="append", type=learner_setting, default=[],
                   metavar="NAME=VALUE",
                   help="override a LearnerConfig field for learner and expert in every domain, "
                        "e.g. scaled_distance=false for the paper's raw units (repeatable)")
    p.add_argument("--db", metavar="URL", default=None,
                   help="fan the runs out as jobs to the `tpq worker --db URL` processes of this "
                        "PostgreSQL database (postgresql+psycopg://...) instead of running them "
                        "here; --jobs is then unused")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)

"""``tpq bench``: throughput benchmarks, one sub-command per benchmark.

Each benchmark is a :class:`Benchmark` in :data:`BENCHMARKS` (name -> configure + measure). The
shared options ``--json`` and ``--out DIR`` belong to every benchmark: the result, a JSON object,
is printed (as JSON with ``--json``, else as a table) and written to ``DIR/<name>.json``
(default ``bench/results``). To add ``tpq bench posterior``, write its ``measure(args) -> dict``
and its ``configure(parser)`` and add one entry to :data:`BENCHMARKS`.

``tpq bench rollouts`` times :func:`core.rollout.rollout` with the score (``with_score=True``)
for every domain: a batch of P policies drawn from the prior N(0, 2 I) × Q start states from
P̂0 × N samples, each rolled out for the domain's query length K. The rate counts every
(rollout, step) pair of the batch, absorbed ones included, and uses the fastest of ``--repeats``
timed calls after one warm-up call, timed by default in CPU seconds of the process (``--clock``);
see :func:`bench_rollouts` for the clock and the time budget that keeps slow domains to one call.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.commands._args import domain_name, learner_setting, positive_int
from app.domains import domain_names, get_domain
from app.experiments.bench_learner import bench_posterior, bench_select
from core.rollout import rollout

__all__ = ["BENCHMARKS", "Benchmark", "register", "bench_rollouts", "batch_layout"]

#: standard deviation of the prior the benchmark policies are drawn from (the paper's σ² = 2;
#: docs/model.md, "Prior and posterior")
_PRIOR_SD = math.sqrt(2.0)


@dataclass(frozen=True)
class Benchmark:
    """One ``tpq bench <name>`` sub-command."""

    help: str
    #: adds the benchmark's own options to its sub-parser
    configure: Callable[[argparse.ArgumentParser], None]
    #: runs the benchmark and returns its JSON-serialisable result
    measure: Callable[[argparse.Namespace], dict[str, Any]]
    #: renders the result as text for the terminal
    table: Callable[[dict[str, Any]], str]


# ---- rollouts -------------------------------------------------------------------------------


def batch_layout(batch: int) -> tuple[int, int, int]:
    """``(P, Q, N)`` with P ≤ 10 policies, N ≤ 10 samples and P·Q·N ≥ ``batch`` (= for 10⁴)."""
    if batch < 1:
        raise ValueError(f"batch must be >= 1, got {batch}")
    P = min(10, batch)
    N = max(1, min(10, batch // P))
    Q = math.ceil(batch / (P * N))
    return P, Q, N


#: the clocks ``--clock`` offers: CPU seconds of this process, or elapsed seconds
CLOCKS: dict[str, Callable[[], float]] = {"cpu": time.process_time, "wall": time.perf_counter}


def bench_rollouts(
    names: tuple[str, ...],
    batch: int,
    repeats: int,
    seed: int,
    budget: float = 10.0,
    clock: str = "cpu",
) -> dict[str, dict[str, Any]]:
    """Rollout throughput with score per domain -> ``{name: {state_steps_per_s, batch, K}}``.

    Each domain gets one warm-up call (all of them first, see below) and up to ``repeats`` timed
    calls, fewer once the timed calls have taken ``budget`` seconds; if the warm-up alone took
    longer than ``budget``, its time is the measurement (so a slow domain costs one call, not
    ``repeats + 1``).

    ``clock="cpu"`` times the CPU seconds of this process: the rate of one core, undisturbed by
    other processes sharing the machine (NumPy runs these rollouts on one thread; a library that
    used more would be charged for all of them). ``clock="wall"`` times elapsed seconds.
    """
    if clock not in CLOCKS:
        raise ValueError(f"clock must be one of {sorted(CLOCKS)}, got {clock!r}")
    now = CLOCKS[clock]
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    if not budget > 0:
        raise ValueError(f"budget must be > 0 seconds, got {budget}")
    P, Q, N = batch_layout(batch)
    # Every domain's warm-up call runs before any domain is timed. Until a process has freed
    # a few large arrays, glibc's malloc keeps mapping fresh pages for each call's arrays and
    # trimming them afterwards (≈ 2000 page faults per Mountain Car call; 9.5 against 11-12 M
    # state-steps/s measured); a long-running process is past that state.
    runs = []
    for name in names:
        domain = get_domain(name)
        rng = np.random.default_rng(seed)
        thetas = _PRIOR_SD * rng.standard_normal((P, *domain.theta_shape))
        starts = domain.sample_query_start(Q, rng)
        t0 = now()
        rollout(domain, thetas, starts, N, domain.K, rng, with_score=True)
        runs.append((name, domain, thetas, starts, rng, now() - t0))
    results: dict[str, dict[str, Any]] = {}
    for name, domain, thetas, starts, rng, warm in runs:
        K = domain.K
        # a domain slower than the budget per call is measured by its warm-up call alone
        best = warm if warm > budget else math.inf
        spent = 0.0
        for _ in range(repeats if warm <= budget else 0):
            t0 = now()
            rollout(domain, thetas, starts, N, K, rng, with_score=True)
            dt = now() - t0
            best, spent = min(best, dt), spent + dt
            if spent > budget:
                break
        results[name] = {"state_steps_per_s": P * Q * N * K / best, "batch": P * Q * N, "K": K}
    return results


def _configure_rollouts(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--batch",
        type=positive_int,
        default=10_000,
        metavar="N",
        help="rollouts per call, at least N (default 10000)",
    )
    parser.add_argument(
        "--repeats",
        type=positive_int,
        default=10,
        metavar="R",
        help="timed calls per domain; the fastest counts (default 10)",
    )
    parser.add_argument(
        "--domains",
        nargs="+",
        type=domain_name,
        default=None,
        metavar="NAME",
        help="domains to measure (default: all)",
    )
    parser.add_argument(
        "--budget",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="stop repeating a domain's timed calls after this long (default 10)",
    )
    parser.add_argument(
        "--clock",
        choices=sorted(CLOCKS),
        default="cpu",
        help="cpu: CPU seconds of this process (one core, robust on a shared machine); "
        "wall: elapsed seconds (default cpu)",
    )
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")


def _measure_rollouts(args: argparse.Namespace) -> dict[str, Any]:
    return bench_rollouts(
        tuple(args.domains or domain_names()), args.batch, args.repeats, args.seed, args.budget, args.clock
    )


def _table_rollouts(result: dict[str, Any]) -> str:
    head = f"{'domain':<26}{'batch':>8}{'K':>6}{'M state-steps/s':>18}"
    lines = [head, "-" * len(head)]
    for name, row in result.items():
        lines.append(
            f"{name:<26}{row['batch']:>8}{row['K']:>6}{row['state_steps_per_s'] / 1e6:>18.2f}"
        )
    lines.append("core.rollout.rollout with score; fastest of the timed calls (see --clock)")
    return "\n".join(lines)


# ---- learner (app/experiments/bench_learner.py) -----------------------------------------


def _configure_learner(parser: argparse.ArgumentParser) -> None:
    from core.domains import PAPER_DOMAINS

    parser.add_argument("--domains", nargs="+", type=domain_name, default=list(PAPER_DOMAINS),
                        metavar="NAME", help="domains to measure (default: the paper's four)")
    parser.add_argument("--answers", type=positive_int, default=50, metavar="D",
                        help="answers in the session when measured (default 50)")
    parser.add_argument("--repeats", type=positive_int, default=3, metavar="R",
                        help="timed repeats; the median counts (default 3)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument("--set", dest="settings", action="append", type=learner_setting,
                        default=[], metavar="NAME=VALUE",
                        help="override a LearnerConfig field, e.g. smc=false (repeatable)")


def _table_learner(result: dict[str, Any], keys: tuple[str, ...]) -> str:
    widths = [max(14, len(k) + 2) for k in keys]
    head = f"{'domain':<26}" + "".join(f"{k:>{w}}" for k, w in zip(keys, widths, strict=True))
    lines = [head, "-" * len(head)]
    for name, row in result.items():
        lines.append(f"{name:<26}" + "".join(f"{row[k]:>{w}.3f}"
                                             for k, w in zip(keys, widths, strict=True)))
    lines.append("median of the timed repeats, wall-clock seconds (*_cpu_s: CPU seconds of this "
                 "process), one process")
    return "\n".join(lines)


#: every ``tpq bench`` sub-command, by name
BENCHMARKS: dict[str, Benchmark] = {
    "rollouts": Benchmark(
        help="state-steps per second of core.rollout.rollout (with score) per domain",
        configure=_configure_rollouts,
        measure=_measure_rollouts,
        table=_table_rollouts,
    ),
    "posterior": Benchmark(
        help="one warm-started posterior resample after the 50th answer, per domain",
        configure=lambda p: _configure_learner(p),
        measure=lambda a: bench_posterior(tuple(a.domains), a.answers, a.repeats, a.seed,
                                          **dict(a.settings)),
        table=lambda r: _table_learner(r, ("resample_s", "resample_cpu_s", "ess", "ess_per_s",
                                            "acceptance")),
    ),
    "select": Benchmark(
        help="time of Random, QBD, EBC and BALD query selection, per domain",
        configure=lambda p: _configure_learner(p),
        measure=lambda a: bench_select(tuple(a.domains), a.answers, a.repeats, a.seed,
                                       **dict(a.settings)),
        table=lambda r: _table_learner(r, ("random_s", "qbd_s", "ebc_s", "bald_s",
                                           "ebc_over_qbd", "bald_over_ebc")),
    ),
}


# ---- command line ---------------------------------------------------------------------------


def _run(args: argparse.Namespace) -> int:
    bench = BENCHMARKS[args.benchmark]
    result = bench.measure(args)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=2)
    (out / f"{args.benchmark}.json").write_text(text + "\n")
    print(text if args.json else bench.table(result))
    if not args.json:
        print(f"written to {out / f'{args.benchmark}.json'}", file=sys.stderr)
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="run throughput benchmarks",
        description=__doc__.splitlines()[0].split(": ", 1)[1],
    )
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", action="store_true", help="print the result as JSON")
    common.add_argument(
        "--out",
        default="bench/results",
        metavar="DIR",
        help="directory of <benchmark>.json (default bench/results)",
    )
    sub = parser.add_subparsers(dest="benchmark", required=True, metavar="BENCHMARK")
    for name, bench in BENCHMARKS.items():
        p = sub.add_parser(name, parents=[common], help=bench.help, description=bench.help)
        bench.configure(p)
        p.set_defaults(func=_run)

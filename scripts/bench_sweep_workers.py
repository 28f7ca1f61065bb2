"""Benchmark: one experiment sweep fanned out to 1 and then 2 ``tpq worker`` processes.

    python scripts/bench_sweep_workers.py [--runs 12] [--queries 50] [--domain mountain_car]
                                          [--selector ebc] [--out bench/results] [--name sweep-workers]

Starts a throwaway PostgreSQL server (Debian's ``postgresql``, as the tests do), then for each
worker count: a fresh database, that many ``tpq worker`` processes, and ``tpq experiment --db``
of the same sweep, timed from the driver's start until ``curves.csv`` is written (the workers
are started, and have registered, before the clock starts). Both sweeps must write the same rows
as each other; the wall times and their ratio go to ``<out>/<name>.json``. On a 2-core machine
the ideal ratio is 2.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app import jobs  # noqa: E402
from app.experiments.sweep import run_experiment  # noqa: E402
from app.experiments.tasks import ExperimentSpec  # noqa: E402
from tests.postgres_support import PostgresServer  # noqa: E402


def _workers_registered(url: str, n: int, timeout: float = 60.0) -> None:
    from sqlalchemy import text

    from db.engine import make_engine

    engine = make_engine(url)
    deadline = time.monotonic() + timeout
    try:
        while True:
            with engine.connect() as conn:
                if conn.scalar(text("SELECT count(*) FROM procrastinate_workers")) >= n:
                    return
            if time.monotonic() > deadline:
                raise RuntimeError(f"{n} workers did not register within {timeout} s")
            time.sleep(0.1)
    finally:
        engine.dispose()


def sweep(pg: PostgresServer, spec: ExperimentSpec, n_workers: int, tmp: Path) -> tuple[float, str]:
    url = pg.new_database()
    jobs.prepare_database(url)
    procs = [subprocess.Popen([sys.executable, "-m", "app.cli", "worker", "--db", url],
                              stdout=(tmp / f"w{n_workers}-{i}.log").open("wb"),
                              stderr=subprocess.STDOUT, cwd=ROOT) for i in range(n_workers)]
    try:
        _workers_registered(url, n_workers)
        t0 = time.perf_counter()
        csv = run_experiment(tmp / f"out{n_workers}", spec, progress=False, db=url, poll_s=0.1)
        return time.perf_counter() - t0, csv.read_text()
    finally:
        for p in procs:
            p.send_signal(signal.SIGTERM)
        for p in procs:
            p.wait(60)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=12)
    p.add_argument("--queries", type=int, default=50)
    p.add_argument("--domain", default="mountain_car")
    p.add_argument("--selector", default="ebc")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    p.add_argument("--name", default="sweep-workers")
    args = p.parse_args(argv)
    spec = ExperimentSpec((args.domain,), (args.selector,), args.queries, args.runs, 0)
    pg = PostgresServer()
    try:
        with tempfile.TemporaryDirectory() as d:
            one, rows_one = sweep(pg, spec, 1, Path(d))
            two, rows_two = sweep(pg, spec, 2, Path(d))
    finally:
        pg.stop()
    if rows_one != rows_two:
        raise SystemExit("the two sweeps wrote different rows")
    result = {
        "benchmark": "sweep-workers",
        "when": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "sweep": spec.to_dict(),
        "wall_s": {"1 worker": round(one, 2), "2 workers": round(two, 2)},
        "ratio_1_to_2": round(one / two, 3),
        "same_rows": True,
        "machine": {"cpus": os.cpu_count(), "loadavg_before": os.getloadavg()},
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

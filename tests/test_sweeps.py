"""Experiment sweeps fanned out to ``tpq worker`` processes through a real PostgreSQL server.

The workers are real processes of the ``tpq worker`` command; the queue is procrastinate's, in
the database that :mod:`tests.postgres_support` starts. A sweep must give the rows of the local
run for the same seed, and a SIGKILLed worker's run must be redone by another worker, once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from app import jobs
from app.experiment import ExperimentSpec, run_experiment
from db.engine import make_engine
from db.models import SweepRunRow


def _worker(url: str, log: Path, stalled_after: float = 2.0) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", "worker", "--db", url, "--stalled-after",
         str(stalled_after)], stdout=log.open("wb"), stderr=subprocess.STDOUT)


def _stop(procs: list[subprocess.Popen[bytes]]) -> None:
    for p in procs:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()


def _sweep_rows(url: str) -> list[tuple[str, str, int, str]]:
    engine = make_engine(url)
    try:
        with Session(engine) as db:
            return [(r.domain, r.selector, r.run, r.worker)
                    for r in db.scalars(select(SweepRunRow).order_by(SweepRunRow.id))]
    finally:
        engine.dispose()


def test_a_sweep_on_two_workers_writes_the_rows_of_the_local_run(postgres, tmp_path):
    url = postgres.new_database()
    spec = ExperimentSpec(("mountain_car",), ("random", "qbd"), 6, 3, 4, eval_every=3)
    local = run_experiment(tmp_path / "local", spec, progress=False)
    workers = [_worker(url, tmp_path / f"w{i}.log") for i in range(2)]
    try:
        fanned = run_experiment(tmp_path / "fanned", spec, progress=False, db=url, poll_s=0.2)
        # a run whose task raises on its worker is an error naming the run, not a wait forever
        broken = ExperimentSpec(("mountain_car",), ("random",), 2, 1, 0, settings={"bogus": 1})
        with pytest.raises(RuntimeError, match="run 0 of random on mountain_car failed on its "
                                               "worker"):
            run_experiment(tmp_path / "broken", broken, progress=False, db=url, poll_s=0.2)
    finally:
        _stop(workers)
    assert fanned.read_text() == local.read_text()
    rows = _sweep_rows(url)
    assert sorted((d, s, r) for d, s, r, _ in rows) == sorted(
        ("mountain_car", s, r) for s in ("random", "qbd") for r in range(3))
    # asked again, the sweep finds its runs in the database and queues nothing
    again = run_experiment(tmp_path / "again", spec, progress=False, db=url, poll_s=0.2)
    assert again.read_text() == local.read_text()
    assert len(_sweep_rows(url)) == 6


def test_the_run_of_a_sigkilled_worker_is_redone_by_another_once(postgres, tmp_path):
    url = postgres.new_database()
    spec = ExperimentSpec(("mountain_car",), ("qbd",), 30, 1, 7, eval_every=10)
    local = run_experiment(tmp_path / "local", spec, progress=False)
    jobs.prepare_database(url)
    first = _worker(url, tmp_path / "first.log")
    second = None
    result: dict[str, object] = {}

    def drive() -> None:
        try:
            result["csv"] = run_experiment(tmp_path / "fanned", spec, progress=False, db=url,
                                           poll_s=0.2)
        except Exception as exc:  # reported by the assertion below
            result["error"] = exc

    driver = threading.Thread(target=drive, daemon=True)
    driver.start()
    try:
        app = jobs.job_app(url)
        deadline = time.monotonic() + 60
        with app.open():
            while not any(j.status == "doing" for j in app.job_manager.list_jobs()):
                assert time.monotonic() < deadline, (tmp_path / "first.log").read_text()
                time.sleep(0.05)
            first.send_signal(signal.SIGKILL)  # mid-run: no result, no goodbye to the queue
            first.wait(10)
            second = _worker(url, tmp_path / "second.log")
            driver.join(120)
            statuses = sorted(j.status for j in app.job_manager.list_jobs())
    finally:
        _stop([p for p in (first, second) if p is not None])
    assert not driver.is_alive() and "error" not in result, result
    assert Path(result["csv"]).read_text() == local.read_text()
    rows = _sweep_rows(url)
    assert len(rows) == 1 and rows[0][3].endswith(f":{second.pid}")
    assert statuses == ["succeeded"]  # the killed attempt was retried, not duplicated
    assert "held by a silent worker; queued again" in (tmp_path / "second.log").read_text()


def test_workers_refuse_what_they_cannot_use(tmp_path):
    run = [sys.executable, "-m", "app.cli", "worker"]
    env = {k: v for k, v in os.environ.items() if k != "TPQ_DATABASE_URL"}
    for args, needle in [
        ([], "--db URL (or TPQ_DATABASE_URL) is required"),
        (["--db", f"sqlite:///{tmp_path}/x.sqlite3"], "workers need a PostgreSQL database"),
        (["--db", "postgresql+psycopg://u@/d", "--queues", "learner"], "unknown queue 'learner'"),
        (["--db", "postgresql+psycopg://u@/d", "--stalled-after", "0"], "--stalled-after must"),
    ]:
        p = subprocess.run(run + args, capture_output=True, text=True, env=env, timeout=60)
        assert p.returncode == 2 and needle in p.stderr, (args, p.stderr)
    assert not (tmp_path / "x.sqlite3").exists()
    with pytest.raises(ValueError, match="workers need a PostgreSQL database"):
        run_experiment(tmp_path / "out", ExperimentSpec(("mountain_car",), ("random",), 2, 1, 0),
                       progress=False, db=f"sqlite:///{tmp_path}/y.sqlite3")
    assert not (tmp_path / "y.sqlite3").exists() and not (tmp_path / "out").exists()

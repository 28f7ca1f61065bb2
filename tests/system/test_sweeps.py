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
from app.experiments.sweep import run_experiment
from app.experiments.tasks import ExperimentSpec
from db.engine import make_engine
from db.models import SweepRunRow
from tests.server_support import start_worker, stop_processes


def _worker(url: str, log: Path, stalled_after: float = 5.0) -> subprocess.Popen[bytes]:
    return start_worker(url, log, stalled_after)


_stop = stop_processes


def _sweep_rows(url: str) -> list[tuple[str, str, int, str]]:
    engine = make_engine(url)
    try:
        with Session(engine) as db:
            return [(r.domain, r.selector, r.run, r.worker)
                    for r in db.scalars(select(SweepRunRow).order_by(SweepRunRow.id))]
    finally:
        engine.dispose()


def _jobs(url: str) -> list:
    app = jobs.job_app(url)
    with app.open():
        return app.job_manager.list_jobs(task=jobs.EXPERIMENT_RUN_TASK)


def _wait_for_a_running_job(app, log: Path) -> None:
    deadline = time.monotonic() + 60
    # the sweep's run (workers also run the learner's periodic re-derivation)
    while not any(j.status == "doing"
                  for j in app.job_manager.list_jobs(task=jobs.EXPERIMENT_RUN_TASK)):
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)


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
    # asked again (to resume, or from another machine), the sweep finds its runs in the
    # database and queues nothing: no worker is running, so a queued job would wait forever
    n_jobs = len(_jobs(url))
    again = run_experiment(tmp_path / "again", spec, progress=False, db=url, poll_s=0.2)
    assert again.read_text() == local.read_text()
    assert len(_sweep_rows(url)) == 6 and len(_jobs(url)) == n_jobs


def test_the_run_of_a_sigkilled_worker_is_redone_by_another_once(postgres, tmp_path):
    url = postgres.new_database()
    spec = ExperimentSpec(("mountain_car",), ("qbd",), 30, 1, 7, eval_every=10)
    local = run_experiment(tmp_path / "local", spec, progress=False)
    jobs.prepare_database(url)
    first = _worker(url, tmp_path / "first.log", stalled_after=3)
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
        with app.open():
            _wait_for_a_running_job(app, tmp_path / "first.log")
            first.send_signal(signal.SIGKILL)  # mid-run: no result, no goodbye to the queue
            first.wait(10)
            second = _worker(url, tmp_path / "second.log", stalled_after=3)
            driver.join(120)
            statuses = sorted(j.status for j in app.job_manager.list_jobs(
                task=jobs.EXPERIMENT_RUN_TASK))
    finally:
        _stop([p for p in (first, second) if p is not None])
    assert not driver.is_alive() and "error" not in result, result
    assert Path(result["csv"]).read_text() == local.read_text()
    rows = _sweep_rows(url)
    assert len(rows) == 1 and rows[0][3].endswith(f":{second.pid}")
    assert statuses == ["succeeded"]  # the killed attempt was retried, not duplicated
    assert "held by a silent worker; queued again" in (tmp_path / "second.log").read_text()


def test_a_stopped_worker_finishes_its_run_and_no_other_worker_redoes_it(postgres, tmp_path):
    """SIGTERM ends procrastinate's heartbeat before the running job; the job's own heartbeat
    must keep it from looking abandoned to a watching worker with a short --stalled-after."""
    url = postgres.new_database()
    spec = ExperimentSpec(("mountain_car",), ("qbd",), 80, 1, 8, eval_every=40)
    jobs.prepare_database(url)
    first = _worker(url, tmp_path / "first.log", stalled_after=1.5)
    watcher = _worker(url, tmp_path / "watcher.log", stalled_after=1.5)
    driver = threading.Thread(target=run_experiment, args=(tmp_path / "out", spec),
                              kwargs=dict(progress=False, db=url, poll_s=0.2), daemon=True)
    driver.start()
    try:
        app = jobs.job_app(url)
        with app.open():
            _wait_for_a_running_job(app, tmp_path / "first.log")
            holder = next(j for j in app.job_manager.list_jobs(task=jobs.EXPERIMENT_RUN_TASK)
                          if j.status == "doing")
            # stop whichever worker holds it (both also run the learner's periodic jobs); the
            # other keeps watching for stalled jobs
            started = f"{jobs.EXPERIMENT_RUN_TASK}[{holder.id}]"
            ran_on, other = (first, watcher) if started in (
                tmp_path / "first.log").read_text() else (watcher, first)
            ran_on.send_signal(signal.SIGTERM)
            assert ran_on.wait(120) == 0
            driver.join(120)
            final = app.job_manager.list_jobs(task=jobs.EXPERIMENT_RUN_TASK)
    finally:
        _stop([first, watcher])
    assert not driver.is_alive()
    # one job, tried once (procrastinate counts the attempt when the job finishes)
    assert [(j.id, j.status, j.attempts) for j in final] == [(holder.id, "succeeded", 1)]
    rows = _sweep_rows(url)
    assert len(rows) == 1 and rows[0][3].endswith(f":{ran_on.pid}")
    assert "queued again" not in (tmp_path / "first.log").read_text() + (
        tmp_path / "watcher.log").read_text()
    assert other.pid != ran_on.pid


def test_a_sweep_names_a_database_it_cannot_reach(tmp_path):
    bad = f"postgresql+psycopg://tpq:secret@/tpq?host={tmp_path}"
    p = subprocess.run([sys.executable, "-m", "app.cli", "experiment", "--domain", "mountain_car",
                        "--selectors", "random", "--queries", "2", "--runs", "1", "--out",
                        str(tmp_path / "out"), "--db", bad, "--no-progress"],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    assert "tpq experiment: error: cannot use the database postgresql+psycopg://tpq:***@" in p.stderr
    assert "secret" not in p.stderr and "Traceback" not in p.stderr


def test_workers_refuse_what_they_cannot_use(tmp_path):
    run = [sys.executable, "-m", "app.cli", "worker"]
    env = {k: v for k, v in os.environ.items() if k != "TPQ_DATABASE_URL"}
    for args, needle in [
        ([], "--db URL (or TPQ_DATABASE_URL) is required"),
        (["--db", f"sqlite:///{tmp_path}/x.sqlite3"], "workers need a PostgreSQL database"),
        (["--db", "postgresql+psycopg://u@/d", "--queues", "learner,speculate"],
         "unknown queue 'speculate'; known: learner, experiments"),
        (["--db", "postgresql+psycopg://u@/d", "--stalled-after", "0"], "--stalled-after must"),
    ]:
        p = subprocess.run(run + args, capture_output=True, text=True, env=env, timeout=60)
        assert p.returncode == 2 and needle in p.stderr, (args, p.stderr)
    assert not (tmp_path / "x.sqlite3").exists()
    with pytest.raises(ValueError, match="workers need a PostgreSQL database"):
        run_experiment(tmp_path / "out", ExperimentSpec(("mountain_car",), ("random",), 2, 1, 0),
                       progress=False, db=f"sqlite:///{tmp_path}/y.sqlite3")
    assert not (tmp_path / "y.sqlite3").exists() and not (tmp_path / "out").exists()

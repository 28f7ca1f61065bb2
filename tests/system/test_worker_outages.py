"""Outages of the database and of workers, with API replicas and ``tpq worker`` processes as real
processes on a real PostgreSQL server: a restart in the middle of a person's answers is ridden
out (the workers reconnect) and the session goes on to its end as if nothing had happened;
``/health`` says when no worker is alive; a worker exits non-zero only when it cannot go on; a
worker stopped (SIGSTOP) long enough for its job to be redone elsewhere goes on after SIGCONT."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from app import jobs
from tests.server_support import Server, start_worker, stop_processes
from tests.sessions_support import TINY, replay_export
from tests.system.test_replicas import _body, _counts, _current_query, _export, _finished

DEADLINE = 120.0


def _health(c: httpx.Client) -> dict:
    r = c.get("/api/v1/health")
    assert r.status_code == 200, r.text
    return r.json()


def _until(predicate, what: str, timeout: float = DEADLINE) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, what
        time.sleep(0.2)


def test_workers_ride_out_database_restarts_in_the_middle_of_answering(own_postgres, tmp_path):
    url = own_postgres.new_database()
    jobs.prepare_database(url)
    logs = [tmp_path / f"w{i}.log" for i in range(2)]
    workers = [start_worker(url, log, 3.0) for log in logs]
    replica = Server(tmp_path / "unused.sqlite3", tmp_path / "api.log", database=url,
                     args=("--no-workers",))
    try:
        replica.start()
        c = httpx.Client(base_url=replica.url, timeout=30)
        _until(lambda: _health(c)["workers"] == 2, "both workers seen")
        r = c.post("/api/v1/sessions", json={"domain": "mountain_car", "selector": "qbd",
                                             "expert": "human", "seed": 7, "max_queries": 6,
                                             "settings": TINY})
        assert r.status_code == 201, r.text
        sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        restarts = 0
        for n, choice in enumerate(["A", "B", "A", "equal", "B", "A"]):
            q = _current_query(c, sid, headers)
            assert q["index"] == n
            r = c.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=headers,
                       json={"choice": choice, "response_ms": 700})
            assert r.status_code == 200, r.text
            if n in (1, 3):  # at once after the answer: its step is queued or computing
                own_postgres.restart()
                restarts += 1
        assert _finished(c, sid, headers)["status"] == "finished"
        assert all(w.poll() is None for w in workers), [log.read_text()[-2000:] for log in logs]
        _until(lambda: _health(c) == {"status": "ok", "learner": "workers", "workers": 2,
                                      "detail": None}, "both workers seen after the restarts")
        export = _export(c, sid, headers)
        for log in logs:
            assert "a new one in" in log.read_text()  # each worker did lose its database
        stop_processes(workers)
        assert [w.returncode for w in workers] == [0, 0]  # a stop is still a clean exit
        health = _health(c)  # a stopped worker removes itself: degraded at once
        assert health["status"] == "degraded" and health["workers"] == 0, health
        assert "no tpq worker" in health["detail"]
        assert c.get("/api/v1/health", params={"strict": "true"}).status_code == 503
    finally:
        replica.stop()
        stop_processes(workers)
    assert restarts == 2
    replay_export(export)  # every posterior and query as the answers make them, bit for bit
    # nothing written twice; a posterior is skipped only where newer answers came before its
    # resample started (app.learner.decide: the resample goes straight to them)
    posteriors = [s["n_answers"] for s in export["snapshots"]]
    assert len(set(posteriors)) == len(posteriors) and posteriors[0] == 0 and posteriors[-1] == 6
    assert _counts(url, sid) == (6, 6, len(posteriors))


def _worker_exit(url: str, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "app.cli", "worker", "--db", url, *args],
                          capture_output=True, text=True, timeout=DEADLINE,
                          cwd=Path(__file__).resolve().parents[2])


def test_a_worker_that_cannot_go_on_exits_non_zero_naming_why(own_postgres):
    missing = own_postgres.url("no_such_database")
    done = _worker_exit(missing)
    assert done.returncode == 1
    assert 'database "no_such_database" does not exist' in done.stderr, done.stderr
    own_postgres.stop_server()
    done = _worker_exit(own_postgres.url(), "--give-up-after", "1")
    assert done.returncode == 1
    assert "could not be reached for 1 s" in done.stderr, done.stderr


def test_a_worker_stopped_while_its_job_was_redone_elsewhere_goes_on(postgres, tmp_path):
    url = postgres.new_database()
    jobs.prepare_database(url)
    slow = TINY | {"n_particles": 64, "smc_moves": 3, "n_candidates": 40}  # steps of ~1 s
    first = start_worker(url, tmp_path / "first.log", 3.0)
    second = None
    replica = Server(tmp_path / "unused.sqlite3", tmp_path / "api.log", database=url,
                     args=("--no-workers",))
    try:
        replica.start()
        c = httpx.Client(base_url=replica.url, timeout=30)
        r = c.post("/api/v1/sessions", json=_body(expert="automated", max_queries=4,
                                                  settings=slow, domain="cart_pole"))
        sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        app = jobs.job_app(url)
        with app.open():
            _until(lambda: any(j.status == "doing" and j.task_name == "tpq.advance"
                               for j in app.job_manager.list_jobs()), "a step running")
        first.send_signal(signal.SIGSTOP)  # mid-step, silent: its job is redone elsewhere
        second = start_worker(url, tmp_path / "second.log", 3.0)
        assert _finished(c, sid, headers)["status"] == "finished"
        first.send_signal(signal.SIGCONT)  # its job ends, to find it done by the other
        log = tmp_path / "first.log"
        _until(lambda: "the other worker's result stands" in log.read_text(),
               "the resumed worker noticed its job was taken over")
        stop_processes([second])
        # the resumed worker goes on alone: another session to its end
        r = c.post("/api/v1/sessions", json=_body(expert="automated", max_queries=2))
        other, other_h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        assert _finished(c, other, other_h)["status"] == "finished"
        assert first.poll() is None
    finally:
        replica.stop()
        first.send_signal(signal.SIGCONT)
        stop_processes([first] + ([second] if second is not None else []))
    assert "Task exception was never retrieved" not in log.read_text()
    assert _counts(url, sid) == (4, 4, 5)

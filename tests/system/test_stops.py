"""Stops and failures: what may mark a session failed, and what a stop of any kind leaves.

- In process: a lost worker or a stop is never a session failure; an error of the session's own
  computation that comes back fails it with a message, and its owner can retry it.
- For real: ``tpq serve --workers 2`` in its own process group, stopped with SIGINT (Ctrl+C)
  and SIGTERM (systemd, Docker) sent to the whole group mid-resample, restarted on the same
  database: the session goes on from the same query. SIGKILL of the server alone leaves no
  learner process behind.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
from sqlalchemy import text

import app.learner.compute
from app.learner.compute import WorkerLost
from app.sessions.schemas import SessionCreate
from app.sessions.service import Service
from db.engine import make_engine
from db.migrate import upgrade
from tests.server_support import Server
from tests.sessions_support import DEADLINE, TINY, client, current_query, db_url, new_session, poll

API = "/api/v1/sessions"


def _failing_step(monkeypatch, exc: Exception, times: int) -> list[int]:
    """``compute.step`` raises ``exc`` on its first ``times`` calls; returns the number of
    answers of every call, in order."""
    real, calls = app.learner.compute.step, []

    def step(*args, **kwargs):
        calls.append(len(args[5]))  # the choices
        if len(calls) <= times:
            raise exc
        return real(*args, **kwargs)

    monkeypatch.setattr(app.learner.compute, "step", step)
    return calls


def _status(c, sid, h, until):
    return poll(c, f"{API}/{sid}", h, lambda r: until(r.json())).json()


def test_a_lost_worker_is_not_a_session_failure(tmp_path, monkeypatch):
    calls = _failing_step(monkeypatch, WorkerLost("the worker died"), times=2)
    with client(tmp_path) as c:
        sid, h, _ = new_session(c)
        q = current_query(c, sid, h)  # the first step was tried again until it ran
        assert q["index"] == 0 and calls[:3] == [0, 0, 0]
        assert c.get(f"{API}/{sid}", headers=h).json()["status"] == "active"


def test_an_error_that_comes_back_fails_the_session_and_its_owner_retries(tmp_path, monkeypatch):
    calls = _failing_step(monkeypatch, ValueError("the likelihood is NaN"), times=2)
    with client(tmp_path) as c:
        sid, h, _ = new_session(c)
        s = _status(c, sid, h, lambda s: s["status"] != "active")
        assert s["status"] == "failed" and calls == [0, 0]  # computed twice before failing
        assert s["error"] == ("resampling after 0 answers failed 2 times: "
                              "ValueError: the likelihood is NaN")
        assert c.get(f"{API}/{sid}/query", headers=h).status_code == 409
        other = new_session(c)[1]
        assert c.post(f"{API}/{sid}/retry", headers=other).status_code == 403
        r = c.post(f"{API}/{sid}/retry", headers=h)
        assert r.status_code == 200 and r.json()["status"] == "active" and r.json()["error"] is None
        q = current_query(c, sid, h)  # the third computation succeeds
        assert q["index"] == 0
        assert c.post(f"{API}/{sid}/retry", headers=h).status_code == 409  # it is not failed


def test_retry_of_an_unknown_session_is_404(tmp_path):
    with client(tmp_path) as c:
        _, h, _ = new_session(c)
        assert c.post(f"{API}/{'0' * 32}/retry", headers=h).status_code == 404


# ---- real processes ----------------------------------------------------------------------------

SLOW = TINY | {"n_chains": 8, "n_samples": 20, "n_warmup": 20, "n_leapfrog": 8,
               "n_references": 8, "n_rollouts_per_reference": 8}


class GroupServer(Server):
    """``tpq serve`` as the leader of its own process group, as a terminal or systemd runs it."""

    def spawn(self) -> subprocess.Popen[bytes]:
        log = self.log_path.open("ab")
        env = os.environ | {"PYTHONUNBUFFERED": "1"} | self.env
        root = Path(__file__).resolve().parents[2]
        self.proc = subprocess.Popen(self.command(), stdout=log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env, cwd=root,
                                     start_new_session=True)
        log.close()
        self.starts += 1
        return self.proc


def _children(pid: int) -> list[int]:
    """Live processes whose parent is ``pid`` (from /proc)."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_gone(pids: list[int], timeout: float) -> list[int]:
    deadline = time.monotonic() + timeout
    while (left := [p for p in pids if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_a_stop_of_the_process_group_mid_resample_leaves_the_session_resumable(tmp_path, sig):
    server = GroupServer(tmp_path / "tpq.sqlite3", tmp_path / "serve.log", workers=2,
                         database=db_url(tmp_path))
    server.start()
    try:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            r = c.post(API, json={"domain": "cart_pole", "selector": "qbd", "seed": 3,
                                  "max_queries": 6, "settings": SLOW})
            assert r.status_code == 201, r.text
            sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            for trial in range(2):
                q = _wait_query(c, sid, h)
                r = c.post(f"{API}/{sid}/queries/{q['id']}/answer", headers=h,
                           json={"choice": "A", "response_ms": 5})
                assert r.status_code == 200, r.text
                shown = _wait_query(c, sid, h)  # the provisional query; the resample runs on
                workers = _children(server.proc.pid)
                assert len(workers) >= 2, "the learner processes are running"
                os.killpg(server.proc.pid, sig)
                assert server.proc.wait(60) is not None
                assert _wait_gone(workers, 10) == [], "a learner process outlived the stop"
                server.start()
                s = c.get(f"{API}/{sid}", headers=h).json()
                assert s["status"] == "active" and s["error"] is None, s
                assert s["answers"] == trial + 1
                assert _wait_query(c, sid, h)["id"] == shown["id"]  # the same query goes on
    finally:
        if server.running():
            os.killpg(server.proc.pid, signal.SIGKILL)
            server.proc.wait()
    assert "BrokenProcessPool" not in server.log()


def _sigterm_seconds(server: Server) -> float:
    """SIGTERM to the server alone: the seconds until it has exited, after checking that it
    exited cleanly and that no learner process outlived it."""
    workers = _children(server.proc.pid)
    started = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    code = server.proc.wait(120)
    seconds = time.monotonic() - started
    assert code in (0, -signal.SIGTERM), server.log()[-3000:]
    assert _wait_gone(workers, 10) == [], "a learner process outlived the stop"
    return seconds


def test_a_stop_ends_an_evaluation_running_in_a_worker_instead_of_waiting_for_it(tmp_path):
    """SIGTERM to the server alone while its worker processes estimate the MAP policies' returns
    (Bicycle, 1000 episodes: about 40 s on a quiet machine): the jobs end with their processes,
    the stop does not wait for it, and the estimate is left for the next start."""
    url = db_url(tmp_path)
    server = Server(tmp_path / "unused.sqlite3", tmp_path / "serve.log", workers=2,
                    database=url)
    server.start()
    engine = make_engine(url)
    try:
        with httpx.Client(base_url=server.url, timeout=30) as c:
            r = c.post(API, json={"domain": "bicycle", "selector": "random", "expert": "automated",
                                  "seed": 2, "max_queries": 1,
                                  "settings": TINY | {"eval_episodes": 1000}})
            assert r.status_code == 201, r.text
            sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            _status(c, sid, h, lambda s: s["status"] == "finished")
        time.sleep(1.0)  # both workers estimate: the first evaluation since the first step
        seconds = _sigterm_seconds(server)
        with engine.connect() as conn:
            estimated = conn.execute(text(
                "SELECT count(estimated_return) FROM posterior_snapshots")).scalar()
    finally:
        if server.running():
            server.kill()
        engine.dispose()
    assert estimated == 0, "an evaluation finished before the stop: the test stopped nothing"
    assert seconds < 15.0, seconds
    assert "Traceback" not in server.log(), server.log()[-3000:]


def _wait_query(c: httpx.Client, sid: str, h: dict[str, str]) -> dict:
    deadline = time.monotonic() + DEADLINE
    while (r := c.get(f"{API}/{sid}/query", headers=h)).status_code == 202:
        assert time.monotonic() < deadline, "no query"
        time.sleep(0.02)
    assert r.status_code == 200, r.text
    return r.json()


@pytest.mark.slow
def test_sigkill_of_the_server_leaves_no_learner_process(tmp_path):
    server = Server(tmp_path / "tpq.sqlite3", tmp_path / "serve.log", workers=2,
                    database=db_url(tmp_path))
    server.start()
    with httpx.Client(base_url=server.url, timeout=30) as c:  # a session: the workers are busy
        r = c.post(API, json={"domain": "cart_pole", "expert": "automated", "seed": 1,
                              "max_queries": 50, "settings": SLOW})
        assert r.status_code == 201
    time.sleep(1.0)
    # the workers and multiprocessing's resource tracker
    children = _children(server.proc.pid)
    assert len(children) >= 3, children
    server.kill()
    assert _wait_gone(children, 5) == [], "orphaned learner processes"


@pytest.mark.sqlite_only  # no database
def test_experiment_workers_exit_with_their_parent(tmp_path):
    """``tpq experiment --jobs 2`` SIGKILLed: its task processes end too."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "experiment", "--domain", "cart_pole", "--selectors",
         "qbd", "--queries", "50", "--runs", "2", "--jobs", "2", "--no-progress",
         "--out", str(tmp_path / "out")],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=Path(__file__).resolve().parents[2])
    deadline = time.monotonic() + 60
    while len(children := _children(proc.pid)) < 3 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert len(children) >= 3, children
    time.sleep(1.0)  # the workers are in their tasks
    proc.kill()
    proc.wait()
    assert _wait_gone(children, 5) == [], "orphaned experiment processes"


def test_a_worker_whose_parent_died_while_it_started_exits_at_once():
    """The parent's pid comes from the parent: a worker still importing its modules when the
    parent was SIGKILLed has PPID 1 by the time its initializer runs, and must not take that
    for its parent."""
    code = ("import os, time\n"
            "from app.learner.compute import exit_with_parent\n"
            "exit_with_parent(os.getppid() + 10**6, poll_s=0.05)  # a parent that is not there\n"
            "time.sleep(60)\n")
    started = time.monotonic()
    done = subprocess.run([sys.executable, "-c", code], cwd=Path(__file__).resolve().parents[2],
                          timeout=60, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert time.monotonic() - started < 30, "the worker waited for a parent that had gone"


#: an automated session whose resamples take about a quarter of a second (SMC, 64 particles):
#: a few dozen of them keep both workers busy and a resample of each one waiting
BUSY = TINY | {"n_particles": 64, "smc_moves": 4}


def _automated_sessions(url: str, n: int) -> None:
    """``n`` active automated sessions, created straight in the database (no server runs)."""
    engine = make_engine(url)
    upgrade(engine)
    service = Service(engine)
    with service.sessionmaker() as db:
        for seed in range(n):
            service.create_session(db, SessionCreate(
                domain="cart_pole", selector="qbd", expert="automated", seed=seed,
                max_queries=50, settings=BUSY))
    engine.dispose()


def _stop_seconds(tmp_path: Path, url: str, n: int) -> float:
    """Serve ``n`` busy automated sessions with 2 workers until three steps are written (so the
    evaluator waits for the workers, behind every session's next resample), then SIGTERM:
    the seconds until the process has exited, after checking that it exited cleanly."""
    _automated_sessions(url, n)
    server = Server(tmp_path / "unused.sqlite3", tmp_path / f"serve-{n}.log", workers=2,
                    database=url)
    server.start()
    engine = make_engine(url)
    try:
        deadline = time.monotonic() + DEADLINE
        while True:
            with engine.connect() as conn:
                steps = conn.execute(text(
                    "SELECT count(*) FROM posterior_snapshots WHERE n_answers >= 1")).scalar()
            if steps >= 3:
                break
            assert time.monotonic() < deadline, "the learner wrote no steps"
            time.sleep(0.05)
        seconds = _sigterm_seconds(server)
        with engine.connect() as conn:
            states = dict(conn.execute(text(
                "SELECT status, count(*) FROM sessions GROUP BY status")).all())
        assert states == {"active": n}, states  # a stop fails no session
    finally:
        if server.running():
            server.kill()
        engine.dispose()
    assert "Traceback" not in server.log(), server.log()[-3000:]
    return seconds


@pytest.mark.slow
def test_a_stop_does_not_wait_for_the_work_queued_for_every_active_session(
        tmp_path, request, backend):
    """SIGTERM with 100 busy sessions takes no longer than with one: the stop finishes the
    running resamples, not the ones queued for each session (an evaluator's job waiting
    behind all of them, with the stop waiting for it, would take up to a minute; 50 s measured
    with 1,006 sessions)."""
    if backend == "postgresql":
        one, many = (request.getfixturevalue("postgres").new_database() for _ in range(2))
    else:
        one, many = (f"sqlite:///{tmp_path / name}.sqlite3" for name in ("one", "many"))
    alone = _stop_seconds(tmp_path, one, 1)
    crowded = _stop_seconds(tmp_path, many, 100)
    # both stops wait for at most one running resample per worker; waiting for the queued ones
    # would make the crowded one wait for 100 resamples (about 100 x 0.25 s / 2 workers)
    assert crowded <= 2 * alone + 1.0, (alone, crowded)

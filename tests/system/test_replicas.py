"""API replicas without a learner (``tpq serve --no-workers``) and ``tpq worker`` processes on a
real PostgreSQL server: every piece is a real process, the queue is procrastinate's.

A person whose requests alternate between two replicas must see one consistent session whose
every posterior and query replays bit for bit from the answers; an automated session must
give the rows of the embedded server for the same seed; a SIGKILLed worker's step must be
redone by another, a SIGKILLed replica must lose nothing, and an answer stored without its job
(a replica killed between the two) must still get its next query.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import func, select
from sqlalchemy.orm import Session

from app import jobs
from db import crud
from db.engine import make_engine
from db.models import QueryRow, ResponseRow, SnapshotRow, SpeculationRow
from tests.server_support import Server, long_poll_query, start_worker, stop_processes
from tests.sessions_support import TINY, client, replay_export

DEADLINE = 120.0


def _worker(url: str, log: Path, stalled_after: float = 3.0) -> subprocess.Popen[bytes]:
    return start_worker(url, log, stalled_after)


_stop = stop_processes


def _replica(url: str, tmp_path: Path, name: str) -> Server:
    server = Server(tmp_path / "unused.sqlite3", tmp_path / f"{name}.log", database=url,
                    args=("--no-workers",))
    server.start()
    return server


def _body(**kw: Any) -> dict[str, Any]:
    return {"domain": "mountain_car", "selector": "qbd", "expert": "human", "seed": 5,
            "max_queries": 4, "settings": TINY} | kw


def _current_query(c: httpx.Client, sid: str, headers: dict[str, str]) -> dict[str, Any]:
    return long_poll_query(c, sid, headers, DEADLINE)


def _finished(c: httpx.Client, sid: str, headers: dict[str, str]) -> dict[str, Any]:
    deadline = time.monotonic() + DEADLINE
    while (s := c.get(f"/api/v1/sessions/{sid}", headers=headers).json())["status"] == "active":
        assert time.monotonic() < deadline, s
        time.sleep(0.1)
    return s


def _ended_with_posterior(export: dict[str, Any], n: int) -> bool:
    """Whether the exported session has ended and stored its posterior after ``n`` answers."""
    return export["session"]["status"] != "active" and any(
        s["n_answers"] == n for s in export["snapshots"])


def _export(c: httpx.Client, sid: str, headers: dict[str, str]) -> dict[str, Any]:
    """The session's export with every posterior (what ``replay_export`` checks)."""
    return c.get(f"/api/v1/sessions/{sid}/export", headers=headers,
                 params={"posterior": "true"}).json()


def _counts(url: str, sid: str) -> tuple[int, int, int]:
    """(queries, answers, posteriors) stored for the session, duplicates included."""
    engine = make_engine(url)
    try:
        with Session(engine) as db:
            q = db.scalar(select(func.count(QueryRow.id)).where(QueryRow.session_id == sid))
            a = db.scalar(select(func.count(ResponseRow.id)).join(QueryRow).where(
                QueryRow.session_id == sid))
            p = db.scalar(select(func.count(SnapshotRow.id)).where(SnapshotRow.session_id == sid))
            return int(q or 0), int(a or 0), int(p or 0)
    finally:
        engine.dispose()


def test_a_person_alternating_between_two_replicas_sees_one_session(postgres, tmp_path):
    url = postgres.new_database()
    jobs.prepare_database(url)
    workers = [_worker(url, tmp_path / f"w{i}.log") for i in range(2)]
    replicas = []
    try:
        replicas = [_replica(url, tmp_path, f"api{i}") for i in range(2)]
        cs = [httpx.Client(base_url=r.url, timeout=30) for r in replicas]
        r = cs[0].post("/api/v1/sessions", json=_body(max_queries=5))
        assert r.status_code == 201, r.text
        sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        for n, choice in enumerate(["A", "B", "equal", "A", "B"]):
            q = _current_query(cs[n % 2], sid, headers)  # read from one replica ...
            assert q["index"] == n
            r = cs[(n + 1) % 2].post(  # ... answered through the other
                f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=headers,
                json={"choice": choice, "response_ms": 900})
            assert r.status_code == 200, r.text
            # the same answer again through the first replica is the stored one, not a second
            again = cs[n % 2].post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer",
                                   headers=headers, json={"choice": choice, "response_ms": 5})
            assert again.status_code == 200 and again.json()["response_ms"] == 900
        assert _finished(cs[1], sid, headers)["status"] == "finished"
        deadline = time.monotonic() + DEADLINE
        while (policy := cs[0].get(f"/api/v1/sessions/{sid}/policy", headers=headers).json()
               )["n_answers"] != 5:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        export = _export(cs[1], sid, headers)
    finally:
        for server in replicas:
            server.stop()
        _stop(workers)
    assert policy["diagnostics"]["engine"] == "smc"
    # every posterior and query is what the learner computes from the answers, bit for bit
    replay_export(export)
    # no query, answer or posterior twice (a posterior passed over is not there at all)
    assert _counts(url, sid) == (5, 5, len({p["n_answers"] for p in export["snapshots"]}))


def _speculated(url: str, sid: str, done: bool = True) -> set[tuple[int, str]]:
    """The (posterior n, choice) resamples stored for the session, done ones or all."""
    engine = make_engine(url)
    try:
        with Session(engine) as db:
            return {(r.n_answers, r.choice) for r in db.scalars(
                select(SpeculationRow).where(SpeculationRow.session_id == sid))
                if r.posterior is not None or not done}
    finally:
        engine.dispose()


def test_workers_prepare_both_answers_ahead_and_the_step_writes_the_prepared_one(postgres, tmp_path):
    """Speculation as jobs: once query n is posed, workers store posterior n+1 and query n+1
    for "A" and for "B"; the replica serves their branches from the database; the answer's
    step writes the prepared branch instead of computing it; everything replays bit for bit
    and the passed speculations are deleted."""
    url = postgres.new_database()
    jobs.prepare_database(url)
    workers = [_worker(url, tmp_path / "w0.log")]
    replica = None
    try:
        replica = _replica(url, tmp_path, "api")
        with httpx.Client(base_url=replica.url, timeout=30) as c:
            r = c.post("/api/v1/sessions", json=_body(selector="ebc", max_queries=4))
            sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            for n, choice in enumerate("ABBA"):
                q = _current_query(c, sid, headers)
                assert q["index"] == n
                deadline = time.monotonic() + DEADLINE
                while not {(n + 1, "A"), (n + 1, "B")} <= _speculated(url, sid):
                    assert time.monotonic() < deadline, "the answers were not prepared"
                    time.sleep(0.1)
                branches = c.get(f"/api/v1/sessions/{sid}/queries/{q['id']}/branches",
                                 headers=headers).json()
                if n < 3:  # the last answer's branch ends the session: no query to show
                    assert set(branches) >= {"A", "B"}, branches
                r = c.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=headers,
                           json={"choice": choice, "response_ms": 700})
                assert r.status_code == 200, r.text
                if n < 3:
                    assert _current_query(c, sid, headers)["digest"] == branches[choice]["digest"]
            assert _finished(c, sid, headers)["status"] == "finished"
            export = _export(c, sid, headers)
    finally:
        if replica is not None:
            replica.stop()
        _stop(workers)
    replay_export(export)
    assert _counts(url, sid) == (4, 4, 5)
    assert _speculated(url, sid, done=False) == set()  # each step deleted the rows it passed
    assert (tmp_path / "w0.log").read_text().count("was prepared by a resample job") == 4


def test_an_automated_session_on_workers_gives_the_embedded_servers_rows(postgres, tmp_path):
    url = postgres.new_database()
    body = _body(expert="automated", selector="ebc", max_queries=6, seed=21)
    with client(tmp_path / "embedded") as c:  # the embedded default, SQLite, learner in-process
        r = c.post("/api/v1/sessions", json=body)
        sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        deadline = time.monotonic() + DEADLINE
        while c.get(f"/api/v1/sessions/{sid}", headers=headers).json()["status"] == "active":
            assert time.monotonic() < deadline
            time.sleep(0.05)
        embedded = c.get(f"/api/v1/sessions/{sid}/export", headers=headers).json()
    jobs.prepare_database(url)
    workers = [_worker(url, tmp_path / f"w{i}.log") for i in range(2)]
    replica = None
    try:
        replica = _replica(url, tmp_path, "api")
        with httpx.Client(base_url=replica.url, timeout=30) as c:
            r = c.post("/api/v1/sessions", json=body)
            sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            assert _finished(c, sid, headers)["status"] == "finished"
            fanned = c.get(f"/api/v1/sessions/{sid}/export", headers=headers).json()
    finally:
        if replica is not None:
            replica.stop()
        _stop(workers)

    def rows(e: dict[str, Any]) -> list[Any]:
        return [(q["index"], q["start_state"], q["trajectories"], q["thetas"],
                 q["answer"]["choice"]) for q in e["queries"]]

    assert rows(fanned) == rows(embedded)
    assert [s["map_theta"] for s in fanned["snapshots"]] == [
        s["map_theta"] for s in embedded["snapshots"]]


def test_killed_workers_and_replicas_lose_nothing_and_stored_answers_get_their_query(
        postgres, tmp_path):
    url = postgres.new_database()
    jobs.prepare_database(url)
    # steps slow enough (about a second) that a worker is killed in the middle of one
    slow = TINY | {"n_particles": 64, "smc_moves": 3, "n_candidates": 40}
    first = _worker(url, tmp_path / "first.log")
    others: list[subprocess.Popen[bytes]] = []
    replicas = []
    try:
        replicas = [_replica(url, tmp_path, f"api{i}") for i in range(2)]
        c0, c1 = (httpx.Client(base_url=r.url, timeout=30) for r in replicas)
        r = c0.post("/api/v1/sessions", json=_body(expert="automated", max_queries=8,
                                                   settings=slow, domain="cart_pole"))
        auto, auto_h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        app = jobs.job_app(url)
        with app.open():
            deadline = time.monotonic() + DEADLINE
            while not any(j.status == "doing" and j.task_name == "tpq.advance"
                          for j in app.job_manager.list_jobs()):
                assert time.monotonic() < deadline
                time.sleep(0.02)
        first.send_signal(signal.SIGKILL)  # mid-step: no result, no goodbye to the queue
        first.wait(10)
        replicas[0].kill()  # and one API process, with its connections
        others = [_worker(url, tmp_path / f"w{i}.log") for i in range(2)]
        assert _finished(c1, auto, auto_h)["status"] == "finished"

        # a person's answer committed without its job (as if the replica died between the
        # two): the workers' re-derivation from the database must pose the next query
        r = c1.post("/api/v1/sessions", json=_body())
        sid, headers = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        q = _current_query(c1, sid, headers)
        deadline = time.monotonic() + DEADLINE  # both answers prepared: nothing else moves it
        while not {(1, "A"), (1, "B")} <= _speculated(url, sid):
            assert time.monotonic() < deadline, "the answers were not prepared"
            time.sleep(0.1)
        engine = make_engine(url)
        try:
            with Session(engine) as db, db.begin():
                row = crud.get_query(db, sid, q["id"])
                assert row is not None
                crud.add_response(db, row, "A", 700)
        finally:
            engine.dispose()
        assert _current_query(c1, sid, headers)["index"] == 1
    finally:
        for server in replicas:
            server.stop()
        _stop([first, *others])
    assert _counts(url, auto) == (8, 8, 9)
    logs = "".join((tmp_path / f"w{i}.log").read_text() for i in range(2))
    assert "held by a silent worker; queued again" in logs
    assert "re-derived a step of session" in logs


@pytest.mark.parametrize("url", ["sqlite:///x.sqlite3"])
def test_a_replica_without_a_learner_needs_postgresql(url, tmp_path):
    r = subprocess.run([sys.executable, "-m", "app.cli", "serve", "--db", url, "--no-workers"],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode != 0
    assert "needs the PostgreSQL database its workers read" in r.stderr


def test_a_stalled_step_whose_twin_waits_is_ended_so_the_twin_runs(postgres):
    """A person answered while a killed worker held their session's step: the step queued by
    the answer (same queueing lock) waits. Requeueing the stalled one would break the lock's
    uniqueness; left "doing" it would hold the session's lock for ever (measured: one session
    of 100 never finished). It must end, and the twin must be free to run."""
    import asyncio

    import psycopg

    from app.learner.jobs import LEARNER_QUEUE, defer_advance

    url = postgres.new_database()
    jobs.prepare_database(url)
    app = jobs.job_app(url)

    async def scenario() -> dict[int, str]:
        async with app.open_async():
            await asyncio.to_thread(defer_advance, app, "s1", 30)
            with psycopg.connect(jobs.conninfo(url), autocommit=True) as conn:
                worker = conn.execute("SELECT procrastinate_register_worker_v1()").fetchone()[0]
            held = await app.job_manager.fetch_job([LEARNER_QUEUE], worker)
            assert held is not None and held.queueing_lock == "advance:s1"
            with psycopg.connect(jobs.conninfo(url), autocommit=True) as conn:  # it falls silent
                conn.execute("UPDATE procrastinate_workers SET last_heartbeat = now() - "
                             "interval '1 hour' WHERE id = %s", (worker,))
            assert await asyncio.to_thread(defer_advance, app, "s1", 30)  # the twin
            await jobs.redo_stalled_jobs(app, stalled_after=30)
            return {j.id: j.status for j in await app.job_manager.list_jobs_async()}

    statuses = asyncio.run(scenario())
    assert sorted(statuses.values()) == ["aborted", "todo"], statuses


def test_a_study_runs_through_replicas_and_a_worker(postgres, tmp_path):
    """A study created on one replica, a participant joining and answering through the other
    (practice pair and check included), the learning done by a ``tpq worker``: the dashboard's
    results on the first replica, and the session replays bit for bit from its answers."""
    import numpy as np

    from app.studies.simulate import simulate_participant

    admin = "replica-study-admin-token-0123456789"
    url = postgres.new_database()
    jobs.prepare_database(url)
    workers = [_worker(url, tmp_path / "w0.log")]
    replicas = []
    try:
        for i in range(2):
            server = Server(tmp_path / "unused.sqlite3", tmp_path / f"api{i}.log", database=url,
                            args=("--no-workers",), env={"TPQ_ADMIN_TOKEN": admin})
            server.start()
            replicas.append(server)
        h = {"Authorization": f"Bearer {admin}"}
        with httpx.Client(base_url=replicas[0].url, timeout=60) as c0, \
                httpx.Client(base_url=replicas[1].url, timeout=60) as c1:
            r = c0.post("/api/v1/studies", headers=h, json={
                "name": "replicas", "domain": "mountain_car",
                "conditions": [{"selector": "qbd", "settings": TINY}],
                "participants_per_condition": 5, "max_queries": 3, "practice_queries": 1,
                "check_rate": 0.34, "seed": 4})
            assert r.status_code == 201, r.text
            study = r.json()
            done = simulate_participant(c1, study["id"], "r-1", "noiseless",
                                        np.random.default_rng(0))
            assert done.steps == 1 + 1 + 3 and done.completion_code
            results = c0.get(f"/api/v1/studies/{study['id']}/results", headers=h).json()
            (p,) = results["participants"]
            assert (p["stage"], p["answers"], p["checks_answered"]) == ("complete", 3, 1)
            sid = p["session_id"]
            deadline = time.monotonic() + DEADLINE
            # the learner may pass over a posterior whose answers came together (its newest
            # resample makes the older one moot): the session's end and its last posterior
            while not _ended_with_posterior(export := _export(c0, sid, h), 3):
                assert time.monotonic() < deadline, (
                    export["session"], [s["n_answers"] for s in export["snapshots"]])
                time.sleep(0.2)
    finally:
        for server in replicas:
            server.stop()
        _stop(workers)
    replay_export(export)

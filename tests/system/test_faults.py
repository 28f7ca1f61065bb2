"""Faults for real: ``tpq serve`` in a subprocess on loopback, SIGKILLed at random moments while
an automated client answers a human-expert session; two clients answering one query at once;
corrupted and foreign database files.

The promise checked: an answer acknowledged (200) is stored exactly once, the session goes on
after every restart to its end, and what is stored equals a fresh replay of the session from its
seed and stored answers (:func:`tests.sessions_support.replay_export`).
"""

from __future__ import annotations

import hashlib
import os
import sqlite3
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from sqlalchemy import create_engine, text

from db.engine import make_engine
from db.migrate import upgrade
from tests.server_support import Server
from tests.sessions_support import db_url, replay_export

API = "/api/v1/sessions"
SETTINGS = {"n_chains": 4, "n_samples": 3, "n_warmup": 2, "n_candidates": 4,
            "expert_rollouts": 8, "eval_episodes": 2}
#: the client's answer to query i (every kind of answer occurs)
CHOICES = ("A", "B", "A", "equal", "B", "skip")
#: kills per run; a longer soak: ``TPQ_FAULT_KILLS=200 pytest tests/system/test_faults.py -k sigkill``
KILLS = int(os.environ.get("TPQ_FAULT_KILLS", "6"))
MAX_QUERIES = 20
#: a guard against a hang, not a speed target
DEADLINE = 900.0


def _create(server: Server, **body: Any) -> tuple[str, dict[str, str]]:
    payload = {"domain": "mountain_car", "selector": "qbd", "expert": "human", "seed": 7,
               "max_queries": MAX_QUERIES, "settings": SETTINGS} | body
    with httpx.Client(base_url=server.url, timeout=30) as c:
        r = c.post(API, json=payload)
    assert r.status_code == 201, r.text
    return r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}


def _rows(url: str, sql: str, **params: Any) -> list[tuple]:
    """The rows of ``sql`` in the database at ``url`` (either backend), read apart from the server."""
    engine = create_engine(url)
    try:
        with engine.connect() as conn:
            return [tuple(r) for r in conn.execute(text(sql), params)]
    finally:
        engine.dispose()


@dataclass(frozen=True)
class _Kill:
    """Where the next kill lands, by count, not by a timer racing the server: once the client
    has ``answers`` acknowledged answers since the start, ``delay`` seconds into its request
    number ``requests`` from then (with ``answers`` 1 and ``requests`` 0: a few ms after the
    answer, in the resample it started). The client sends nothing more until the kill has
    landed, so a start sees at most ``answers`` + 1 answers however fast or slow the machine."""

    answers: int
    requests: int
    delay: float


class _Client:
    """Answers every query of one session as soon as it appears, remembering each 200."""

    def __init__(self, server: Server, sid: str, headers: dict[str, str]) -> None:
        self.server, self.sid, self.headers = server, sid, headers
        self.acked: dict[int, dict[str, Any]] = {}  # query id -> body of its 200
        #: (query id, choice) sent without a reply yet: sent again after a restart
        self.pending: tuple[int, str] | None = None
        self._answers = self._requests = 0
        self._kill: _Kill | None = None
        self.timer: threading.Timer | None = None

    def _request(self, c: httpx.Client, method: str, path: str, **kw: Any) -> httpx.Response:
        k = self._kill
        if k is not None and self.timer is None and self._answers >= k.answers:
            if self._requests >= k.requests:  # the kill lands during this request or after it
                self.timer = threading.Timer(k.delay, self.server.kill)
                self.timer.start()
            self._requests += 1
        r = c.request(method, path, headers=self.headers, **kw)
        if self.timer is not None:
            self.timer.join()  # nothing more until the kill has landed
        return r

    def _send(self, c: httpx.Client, query_id: int, choice: str) -> None:
        self.pending = (query_id, choice)
        r = self._request(c, "POST", f"{API}/{self.sid}/queries/{query_id}/answer",
                          json={"choice": choice, "response_ms": 5})
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["choice"] == choice and body["query_id"] == query_id
        if query_id in self.acked:  # the same answer again: the same body
            assert body == self.acked[query_id]
        self.acked[query_id] = body
        self.pending = None
        self._answers += 1

    def drive(self, kill: _Kill | None, deadline: float) -> str:
        """Answer until the session ends ("finished") or the server is killed as ``kill``
        says ("killed"; a request to the dead server raises TransportError)."""
        self._kill, self._answers, self._requests, self.timer = kill, 0, 0, None
        with httpx.Client(base_url=self.server.url, timeout=30) as c:
            while time.monotonic() < deadline:
                if self.pending is not None:
                    self._send(c, *self.pending)
                    continue
                r = self._request(c, "GET", f"{API}/{self.sid}/query")
                if r.status_code == 202:
                    time.sleep(0.005)
                    continue
                if r.status_code == 409:
                    assert "finished" in r.json()["detail"], r.text
                    return "finished"
                assert r.status_code == 200, r.text
                q = r.json()
                self._send(c, q["id"], CHOICES[q["index"] % len(CHOICES)])
        raise AssertionError("the session did not finish in time")


def _state(url: str, sid: str) -> tuple[int, int]:
    """(answers stored, answers the newest stored posterior is conditioned on)."""
    answers = _rows(url, "SELECT COUNT(*) FROM responses JOIN queries ON responses.query_id = "
                         "queries.id WHERE queries.session_id = :sid", sid=sid)[0][0]
    snap = _rows(url, "SELECT MAX(n_answers) FROM posterior_snapshots WHERE session_id = :sid",
                 sid=sid)[0][0]
    return answers, -1 if snap is None else snap


@pytest.mark.parametrize("workers", [0, 2], ids=["in-thread", "processes"])
def test_sigkill_at_random_moments_loses_no_acknowledged_answer(tmp_path, workers):
    """In a thread every resample finishes before the next query; with worker processes the
    instant answers get provisional queries, and kills land between them and their resamples.
    Every other kill lands a few ms after an answer (in its resample), the others at a random
    request of the client's loop (:class:`_Kill`)."""
    rng = np.random.default_rng(20261214)
    url = db_url(tmp_path)
    server = Server(tmp_path / "tpq.sqlite3", tmp_path / "serve.log", workers=workers, database=url)
    deadline = time.monotonic() + DEADLINE
    kills = mid_step = 0
    try:
        server.start()
        sid, headers = _create(server)
        client = _Client(server, sid, headers)
        outcome = ""
        while outcome != "finished":
            if not server.running():
                server.start()
            kill = None
            if kills < KILLS:
                after_answer = kills % 2 == 1
                kill = _Kill(answers=1 if after_answer else int(rng.integers(0, 2)),
                             requests=0 if after_answer else int(rng.integers(1, 3)),
                             delay=float(rng.uniform(0.0, 0.01)))
            try:
                outcome = client.drive(kill, deadline)
            except httpx.TransportError:
                assert client.timer is not None or not server.running(), \
                    "a request failed with no kill"
                outcome = "killed"
            if client.timer is not None:
                client.timer.join()  # the kill has happened
            if outcome == "killed" or client.timer is not None:
                server.kill()
                kills += 1
                answers, posterior_n = _state(url, sid)
                mid_step += answers > posterior_n  # killed while posterior n was computed
        server.kill()
        server.start()  # once more, on the finished session
        with httpx.Client(base_url=server.url, timeout=30) as c:
            export = c.get(f"{API}/{sid}/export?posterior=true", headers=headers).json()
    finally:
        server.kill()

    assert kills >= KILLS, f"only {kills} kills before the session finished"
    assert mid_step >= 3, f"only {mid_step} of {kills} kills landed in a resample"
    assert server.starts >= kills + 1
    print(f"{kills} kills, {mid_step} during a resample, {server.starts} starts")
    session = export["session"]
    assert session["status"] == "finished" and session["answers"] == MAX_QUERIES
    # every acknowledged answer is stored, once, as acknowledged; nothing else is stored
    assert [q["index"] for q in export["queries"]] == list(range(MAX_QUERIES))
    by_id = {q["id"]: q["answer"] for q in export["queries"]}
    assert len(client.acked) == MAX_QUERIES and set(client.acked) == set(by_id)
    for qid, body in client.acked.items():
        assert by_id[qid] == body
    per_query = _rows(url, "SELECT query_id, COUNT(*) FROM responses GROUP BY query_id")
    assert sorted(per_query) == sorted((qid, 1) for qid in client.acked)
    provisional = replay_export(export)
    print(f"{provisional} provisional queries")
    if workers == 0:
        assert provisional == 0
        assert [s["n_answers"] for s in export["snapshots"]] == list(range(MAX_QUERIES + 1))
    else:
        assert provisional > 0


def test_two_clients_answering_one_query_at_once_count_once(tmp_path):
    server = Server(tmp_path / "tpq.sqlite3", tmp_path / "serve.log", database=db_url(tmp_path))
    rounds = [("A", "A"), ("A", "B"), ("B", "B"), ("equal", "skip"), ("B", "A"), ("skip", "skip")]
    try:
        server.start()
        sid, headers = _create(server, max_queries=len(rounds))
        clients = [httpx.Client(base_url=server.url, timeout=30) for _ in range(2)]
        poller = httpx.Client(base_url=server.url, timeout=30)
        won: dict[int, str] = {}
        for pair in rounds:
            while (r := poller.get(f"{API}/{sid}/query", headers=headers)).status_code == 202:
                time.sleep(0.005)
            assert r.status_code == 200, r.text
            qid = r.json()["id"]
            barrier = threading.Barrier(2)
            replies: list[httpx.Response | None] = [None, None]

            def go(i: int, choice: str, qid: int = qid, barrier=barrier, replies=replies) -> None:
                barrier.wait()
                replies[i] = clients[i].post(f"{API}/{sid}/queries/{qid}/answer", headers=headers,
                                             json={"choice": choice, "response_ms": 1})

            threads = [threading.Thread(target=go, args=(i, ch)) for i, ch in enumerate(pair)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            codes = sorted(r.status_code for r in replies if r is not None)
            if pair[0] == pair[1]:  # both acknowledged, with one and the same stored answer
                assert codes == [200, 200] and replies[0].json() == replies[1].json()
                won[qid] = pair[0]
            else:
                assert codes == [200, 409], [r.text for r in replies if r is not None]
                ok = next(r for r in replies if r is not None and r.status_code == 200)
                lost = next(r for r in replies if r is not None and r.status_code == 409)
                won[qid] = ok.json()["choice"]
                assert repr(won[qid]) in lost.json()["detail"]
        for c in (*clients, poller):
            c.close()
        stored = dict(_rows(server.database, "SELECT query_id, choice FROM responses"))
        counts = _rows(server.database, "SELECT COUNT(*), COUNT(DISTINCT query_id) FROM responses")[0]
    finally:
        server.kill()
    assert stored == won and counts == (len(rounds), len(rounds))


def _tpq_database(path: Path) -> None:
    """A real, migrated tpq database file with one session, checkpointed into the main file."""
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    with engine.begin() as conn:
        conn.exec_driver_sql(
            "INSERT INTO sessions (id, domain, selector, settings, seed, expert, status, token_hash,"
            " max_queries, created_at) VALUES ('s1', 'mountain_car', 'qbd', '{}', 1, 'human',"
            " 'active', 'x', 3, '2026-01-01 00:00:00')")
    engine.dispose()  # the last connection checkpoints the WAL into the file
    with sqlite3.connect(path) as conn:
        conn.execute("PRAGMA journal_mode=DELETE")
    conn.close()


def _bad_files(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file, words the refusal must contain)."""
    rng = np.random.default_rng(3)
    noise = tmp / "noise.sqlite3"
    noise.write_bytes(rng.bytes(20_000))
    text = tmp / "notes.sqlite3"
    text.write_text("not a database\n" * 100)
    foreign = tmp / "shop.sqlite3"
    with sqlite3.connect(foreign) as conn:
        conn.execute("CREATE TABLE customers (id INTEGER PRIMARY KEY, name TEXT)")
        conn.execute("INSERT INTO customers (name) VALUES ('Ada')")
    conn.close()
    # another program's database that happens to have a "sessions" table too
    lookalike = tmp / "other_app.sqlite3"
    with sqlite3.connect(lookalike) as conn:
        conn.execute("CREATE TABLE sessions (id TEXT PRIMARY KEY, cookie TEXT)")
    conn.close()
    garbled = tmp / "garbled.sqlite3"
    _tpq_database(garbled)
    data = bytearray(garbled.read_bytes())
    page = int.from_bytes(data[16:18], "big")
    assert len(data) >= 4 * page
    data[2 * page:4 * page] = rng.bytes(2 * page)  # pages 3 and 4 (b-tree pages) overwritten
    garbled.write_bytes(bytes(data))
    truncated = tmp / "truncated.sqlite3"
    _tpq_database(truncated)
    truncated.write_bytes(truncated.read_bytes()[: 2 * page + 100])
    return {
        "noise": (noise, "not a SQLite database"),
        "text": (text, "not a SQLite database"),
        "foreign": (foreign, "not a tpq database (tables: customers)"),
        "lookalike": (lookalike, "not a tpq database"),
        "garbled": (garbled, "corrupted"),
        "truncated": (truncated, "corrupted"),
    }


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _unchanged(path: Path, digest: str) -> None:
    assert _digest(path) == digest, f"{path.name} was modified"
    assert not any(Path(f"{path}-{x}").exists() for x in ("wal", "shm", "journal"))


@pytest.mark.sqlite_only
def test_corrupted_or_foreign_database_files_are_refused_and_left_unchanged(tmp_path):
    files = _bad_files(tmp_path)
    before = {name: _digest(path) for name, (path, _) in files.items()}
    for name, (path, words) in files.items():  # the engine every command opens
        with pytest.raises(ValueError, match="refusing to open it") as exc:
            make_engine(f"sqlite:///{path}")
        assert words in str(exc.value) and str(path) in str(exc.value), name
        _unchanged(path, before[name])
    # `tpq serve` itself, on two of them at once: exit 2 with the message, no traceback
    servers = {name: Server(files[name][0], tmp_path / f"{name}.log") for name in ("foreign", "garbled")}
    procs = {name: s.spawn() for name, s in servers.items()}
    try:
        codes = {name: p.wait(timeout=120) for name, p in procs.items()}
    finally:
        for s in servers.values():
            s.kill()
    for name, server in servers.items():
        path, words = files[name]
        log = server.log()
        assert codes[name] == 2 and "tpq serve: error:" in log and words in log, log[-2000:]
        assert "Traceback" not in log, log
        _unchanged(path, before[name])


@pytest.mark.sqlite_only
def test_a_sound_tpq_database_file_is_accepted(tmp_path):
    path = tmp_path / "tpq.sqlite3"
    _tpq_database(path)
    make_engine(f"sqlite:///{path}").dispose()  # no ValueError


@pytest.mark.sqlite_only
@pytest.mark.parametrize("content", [b"", None], ids=["empty", "absent"])
def test_an_empty_or_absent_file_is_a_new_database(tmp_path, content):
    path = tmp_path / "new.sqlite3"
    if content is not None:
        path.write_bytes(content)
    engine = make_engine(f"sqlite:///{path}")
    upgrade(engine)
    engine.dispose()
    assert path.stat().st_size > 0

"""A full disk, for real: the database on a small tmpfs that the test fills up while ``tpq serve``
runs, then frees. SQLite: the database file on it (writes fail with "database or disk is full").
PostgreSQL: the test database in a tablespace on it (writes that need a new block fail with
"could not extend file …: No space left on device", SQLSTATE 53100; PostgreSQL's own WAL stays
on a disk with room, as a careful operator keeps it).

While the disk is full a write it refuses is answered 503 with ``Retry-After`` and a JSON message
(never a plain-text 500), reads and replays go on, a long poll for a query the learner cannot
store says so (503, not "being prepared"), and the learner tries again ever less often
(exponential backoff, :func:`app.sessions.storage.retry_delay`). Once the disk has room again the waiting
session gets its query by itself, and every answer the server acknowledged is there.

Mounting a tmpfs needs root (CAP_SYS_ADMIN), as in CI; elsewhere these tests are skipped.
"""

from __future__ import annotations

import errno
import os
import pwd
import secrets
import sqlite3
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from app.sessions.schemas import SessionCreate
from app.sessions.service import Service
from app.sessions.storage import RETRY_FIRST_S, RETRY_MAX_S
from db.engine import make_engine
from db.migrate import upgrade
from tests.server_support import Server
from tests.sessions_support import DEADLINE, TINY

API = "/api/v1/sessions"
ADMIN = "full-disk-test-admin-token-0123"
BODY = {"domain": "mountain_car", "selector": "qbd", "expert": "human", "seed": 3,
        "max_queries": 4, "settings": TINY}
#: session A's first step is computed on the full disk: with the default settings its posterior
#: (tens of kB) needs new blocks on PostgreSQL too, where small rows still fit in old pages
FIRST_ON_FULL = BODY | {"settings": {}}
#: a study whose consent (incompressible, 20 000 characters) needs new blocks on either database
STUDY = {"name": "full", "domain": "mountain_car", "conditions": [{"selector": "qbd"}],
         "participants_per_condition": 1, "max_queries": 2,
         "consent": secrets.token_urlsafe(15_000)[:20_000]}
#: seconds the disk stays full
FULL_S = 20.0


@pytest.fixture()
def small_disk() -> Iterator[Path]:
    """A 32 MB tmpfs mounted for the test (skipped where mounting is not allowed), owned by
    PostgreSQL's user where there is one (a tablespace must be)."""
    disk = Path(tempfile.mkdtemp(prefix="tpq-disk-"))
    done = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=32m", "tmpfs", str(disk)],
                          capture_output=True, text=True)
    if done.returncode != 0:
        disk.rmdir()
        pytest.skip(f"cannot mount a tmpfs here (needs root): {done.stderr.strip()}")
    try:
        user = pwd.getpwnam("postgres")
        os.chown(disk, user.pw_uid, user.pw_gid)
    except KeyError:
        pass
    try:
        yield disk
    finally:
        if subprocess.run(["umount", str(disk)], capture_output=True).returncode != 0:
            subprocess.run(["umount", "-l", str(disk)], capture_output=True)
        disk.rmdir()


def _fill(disk: Path) -> Path:
    """Write a file until the disk has no block left; returns it (delete it to free the disk)."""
    fill = disk / "fill"
    fd = os.open(fill, os.O_WRONLY | os.O_CREAT, 0o600)
    try:
        chunk = 1 << 16
        while chunk >= 512:
            try:
                os.write(fd, b"\0" * chunk)
            except OSError as exc:
                assert exc.errno == errno.ENOSPC, exc
                chunk //= 2
    finally:
        os.close(fd)
    return fill


def _most_failures(seconds: float) -> int:
    """The most failed tries of one step that the backoff allows in ``seconds``: the first,
    then one after each delay, every delay at least half its ceiling."""
    tries, elapsed, attempt = 1, 0.0, 0
    while True:
        elapsed += 0.5 * min(RETRY_MAX_S, RETRY_FIRST_S * 2 ** attempt)
        if elapsed > seconds:
            return tries
        tries, attempt = tries + 1, attempt + 1


def _is_json_503(r: httpx.Response) -> bool:
    return (r.status_code == 503 and r.headers["content-type"] == "application/json"
            and "cannot store" in r.json()["detail"]
            and 1 <= int(r.headers["retry-after"]) <= 60)


class _SQLite:
    """The database file on the small disk; a connection of the test's own keeps its WAL and
    index file in place between the server's runs, and empties the WAL before the disk is
    filled, so that every write needs new blocks."""

    def __init__(self, disk: Path) -> None:
        self.path = disk / "tpq.sqlite3"
        self.url = f"sqlite:///{self.path}"
        self.hold: sqlite3.Connection | None = None

    def keep_open(self) -> None:
        self.hold = sqlite3.connect(self.path)
        self.hold.execute("SELECT count(*) FROM sessions").fetchall()

    def before_fill(self) -> None:
        assert self.hold is not None
        assert self.hold.execute("PRAGMA wal_checkpoint(TRUNCATE)").fetchall() == [(0, 0, 0)]

    def close(self) -> None:
        if self.hold is not None:
            self.hold.close()


class _Postgres:
    """A database of the test run's PostgreSQL server in a tablespace on the small disk."""

    def __init__(self, disk: Path, server) -> None:
        import psycopg

        self.name = "full_" + uuid.uuid4().hex[:12]
        self._connect = lambda dbname="postgres": psycopg.connect(
            host=str(server.socket), user="postgres", dbname=dbname, autocommit=True)
        with self._connect() as conn:
            conn.execute(f"CREATE TABLESPACE {self.name} LOCATION '{disk}'")
            conn.execute(f"CREATE DATABASE {self.name} TABLESPACE {self.name}")
        self.url = server.url(self.name)

    def keep_open(self) -> None:
        pass

    def before_fill(self) -> None:
        # a first connection to the database writes its relcache init file while there is room
        with self._connect(self.name) as conn:
            conn.execute("SELECT count(*) FROM sessions").fetchall()

    def close(self) -> None:
        with self._connect() as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {self.name} WITH (FORCE)")
            conn.execute(f"DROP TABLESPACE IF EXISTS {self.name}")


@pytest.mark.slow
@pytest.mark.parametrize("store", ["sqlite", "postgresql"])
def test_a_full_disk_is_a_503_the_polls_say_so_the_learner_backs_off_and_it_recovers(
        tmp_path, small_disk, store, request):
    db = (_SQLite(small_disk) if store == "sqlite"
          else _Postgres(small_disk, request.getfixturevalue("postgres")))
    server = Server(tmp_path / "unused.sqlite3", tmp_path / "serve.log", workers=0,
                    database=db.url,
                    env={"TPQ_DATA_DIR": str(small_disk), "TPQ_ADMIN_TOKEN": ADMIN})
    seen: list[httpx.Response] = []

    def keep(r: httpx.Response) -> None:
        r.read()
        seen.append(r)

    c = httpx.Client(base_url=server.url, timeout=60, event_hooks={"response": [keep]})
    try:
        # on a disk with room: session B, whose first answer the server acknowledges
        server.start()
        r = c.post(API, json=BODY)
        assert r.status_code == 201, r.text
        b, bh = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
        q0 = c.get(f"{API}/{b}/query", params={"wait": 30}, headers=bh).json()
        r = c.post(f"{API}/{b}/queries/{q0['id']}/answer", headers=bh,
                   json={"choice": "A", "response_ms": 5})
        assert r.status_code == 200, r.text
        q1 = c.get(f"{API}/{b}/query", params={"wait": 30}, headers=bh).json()
        assert q1["index"] == 1
        # session A, stored while no server runs, so that its first query is computed only
        # once the disk is full
        db.keep_open()
        server.stop()
        engine = make_engine(db.url)
        service = Service(engine)
        with service.sessionmaker() as s:
            view, token = service.create_session(s, SessionCreate(**FIRST_ON_FULL))
        engine.dispose()
        a, ah = view.id, {"Authorization": f"Bearer {token}"}
        db.before_fill()
        fill = _fill(small_disk)

        started = time.monotonic()
        server.start()
        seen.clear()
        r = c.get(f"{API}/{a}/query", params={"wait": 30}, headers=ah)
        assert _is_json_503(r), (r.status_code, r.text)  # before: 202 "being prepared"
        r = c.post("/api/v1/studies", json=STUDY, headers={"Authorization": f"Bearer {ADMIN}"})
        assert _is_json_503(r), (r.status_code, r.text)  # before: a plain-text 500
        # SQLite refuses every write; PostgreSQL may still put a small row in a block it has
        stored = (201, 200) if store == "postgresql" else ()
        r = c.post(API, json=BODY)
        assert r.status_code in stored[:1] or _is_json_503(r), (r.status_code, r.text)
        r = c.post(f"{API}/{b}/queries/{q1['id']}/answer", headers=bh,
                   json={"choice": "B", "response_ms": 5})
        assert r.status_code in stored[1:] or _is_json_503(r), (r.status_code, r.text)
        # reads and replays go on (a replay is served without being cached)
        assert c.get(f"{API}/{b}", headers=bh).status_code == 200
        r = c.get(q1["replay_url"])
        assert r.status_code == 200 and r.content, r.status_code
        # nothing but JSON 503s among the failures, however often one asks
        for _ in range(10):
            c.get(f"{API}/{a}/query", headers=ah)
            c.post(API, json=BODY)
            c.post(f"{API}/{b}/queries/{q1['id']}/answer", headers=bh,
                   json={"choice": "B", "response_ms": 5})
        failed = [r for r in seen if r.status_code >= 400]
        assert all(_is_json_503(r) for r in failed), \
            sorted({(r.status_code, r.text[:80]) for r in failed if not _is_json_503(r)})
        time.sleep(max(0.0, FULL_S - (time.monotonic() - started)))

        full_s = time.monotonic() - started
        tries = sum(a in line and "met a passing fault" in line
                    for line in server.log().splitlines())
        assert 2 <= tries <= _most_failures(full_s), (tries, full_s)  # before: one a second
        fill.unlink()

        # with room again: A's first query comes without anyone's help, and B takes the
        # answer it was refused (or, if it was stored, gives the stored one back); the answer
        # acknowledged before the disk filled is there
        deadline = time.monotonic() + DEADLINE
        while (r := c.get(f"{API}/{a}/query", params={"wait": 5}, headers=ah)).status_code != 200:
            assert r.status_code in (202, 503), (r.status_code, r.text)
            assert time.monotonic() < deadline, "no query once the disk had room again"
            time.sleep(0.2)
        assert r.json()["index"] == 0
        r = c.post(f"{API}/{b}/queries/{q1['id']}/answer", headers=bh,
                   json={"choice": "B", "response_ms": 5})
        assert r.status_code == 200, r.text
        export = c.get(f"{API}/{b}/export", headers=bh).json()
        assert [q["answer"]["choice"] for q in export["queries"] if q["answer"]] == ["A", "B"]
    finally:
        c.close()
        server.stop()
        db.close()
    log = server.log()
    assert "Traceback" not in log and "Internal Server Error" not in log, log[-3000:]


@pytest.mark.slow
@pytest.mark.browser
def test_the_page_says_the_server_cannot_store_and_goes_on_by_itself(tmp_path, small_disk, page):
    """The expert's page over a session whose first query cannot be stored: it shows the
    server's message and goes on asking (before: "being prepared" for as long as the disk
    stayed full), then the query once the disk has room, without anyone's help."""
    db = _SQLite(small_disk)
    engine = make_engine(db.url)
    upgrade(engine)
    service = Service(engine)
    with service.sessionmaker() as s:
        view, token = service.create_session(s, SessionCreate(**BODY))
    db.keep_open()
    engine.dispose()
    db.before_fill()
    fill = _fill(small_disk)
    server = Server(tmp_path / "unused.sqlite3", tmp_path / "serve.log", workers=0,
                    database=db.url, env={"TPQ_DATA_DIR": str(small_disk)})
    try:
        server.start()
        page.goto(f"{server.url}/sessions/{view.id}#token={token}")
        page.wait_for_selector("#error:not([hidden])", timeout=30_000)
        assert "cannot store" in page.locator("#error").inner_text()
        fill.unlink()
        page.wait_for_selector("#replay[data-query-id]", state="attached",
                               timeout=1000 * DEADLINE)
        assert page.locator("#error").is_hidden()
    finally:
        server.stop()
        db.close()


@pytest.mark.slow
def test_a_lost_database_is_a_503_and_the_server_goes_on_once_it_is_back(tmp_path, postgres):
    """The server's PostgreSQL connections cut, and new ones refused, under a running server:
    reads and writes are JSON 503s with ``Retry-After``; once the database takes connections
    again, the same server goes on."""
    import psycopg

    url = postgres.new_database()
    name = url.split("@/", 1)[1].split("?")[0]

    def admin(sql: str) -> None:
        with psycopg.connect(host=str(postgres.socket), user="postgres", dbname="postgres",
                             autocommit=True) as conn:
            conn.execute(sql)

    server = Server(tmp_path / "unused.sqlite3", tmp_path / "serve.log", workers=0,
                    database=url)
    try:
        server.start()
        with httpx.Client(base_url=server.url, timeout=60) as c:
            r = c.post(API, json=BODY)
            sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            q0 = c.get(f"{API}/{sid}/query", params={"wait": 30}, headers=h).json()
            admin(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS false')
            admin(f"SELECT pg_terminate_backend(pid) FROM pg_stat_activity "
                  f"WHERE datname = '{name}'")
            for r in (c.get(f"{API}/{sid}", headers=h), c.post(API, json=BODY),
                      c.post(f"{API}/{sid}/queries/{q0['id']}/answer", headers=h,
                             json={"choice": "A", "response_ms": 5})):
                assert _is_json_503(r), (r.request.method, r.status_code, r.text)
            admin(f'ALTER DATABASE "{name}" ALLOW_CONNECTIONS true')
            r = c.post(f"{API}/{sid}/queries/{q0['id']}/answer", headers=h,
                       json={"choice": "A", "response_ms": 5})
            assert r.status_code == 200, r.text
            assert c.get(f"{API}/{sid}/query", params={"wait": 30},
                         headers=h).json()["index"] == 1
    finally:
        server.stop()
    assert "Internal Server Error" not in server.log(), server.log()[-3000:]

# ---- without a full disk: which errors are the storage's, the backoff, the 500 ---------------


def _sqlite_error(sql: str) -> Exception:
    """The SQLAlchemy error that running ``sql`` raises on an in-memory SQLite database capped
    at two pages (``PRAGMA max_page_count``: SQLite's own "database or disk is full")."""
    engine = make_engine("sqlite://")
    try:
        with engine.begin() as conn:
            conn.exec_driver_sql("PRAGMA max_page_count = 2")
            conn.exec_driver_sql("CREATE TABLE t (x BLOB)")
            conn.exec_driver_sql(sql)
    except Exception as exc:  # noqa: BLE001 (what it raised is the point)
        return exc
    finally:
        engine.dispose()
    raise AssertionError(f"{sql!r} raised nothing")


def test_storage_errors_are_told_apart_from_bugs():
    from sqlalchemy.exc import OperationalError

    from app.sessions.storage import is_storage_error

    full = _sqlite_error("INSERT INTO t VALUES (zeroblob(100000))")
    assert isinstance(full, OperationalError) and "full" in str(full)
    assert is_storage_error(full)
    # SQLite calls a syntax error an OperationalError too: a bug, not a full disk
    typo = _sqlite_error("SELEC 1")
    assert isinstance(typo, OperationalError) and not is_storage_error(typo)
    assert is_storage_error(OSError(errno.ENOSPC, "No space left on device"))
    assert not is_storage_error(OSError(errno.ENOENT, "No such file or directory"))
    assert not is_storage_error(ValueError("a bug"))


def test_the_retry_delay_doubles_up_to_its_cap_with_a_seeded_jitter():
    from app.sessions.storage import retry_delay

    delays = [retry_delay(k, "session") for k in range(12)]
    for k, d in enumerate(delays):
        ceiling = min(RETRY_MAX_S, RETRY_FIRST_S * 2 ** k)
        assert ceiling / 2 <= d < ceiling
    assert delays == [retry_delay(k, "session") for k in range(12)]  # the same for the same
    assert delays != [retry_delay(k, "another") for k in range(12)]  # sessions spread out
    assert retry_delay(10**6, "session") < RETRY_MAX_S


def test_an_unexpected_error_is_a_json_500_and_is_still_raised_for_the_log(tmp_path):
    from fastapi.testclient import TestClient

    from app.main import create_app
    from app.settings import Settings

    app = create_app(Settings(data_dir=tmp_path, run_worker=False))

    def broken() -> None:
        raise RuntimeError("a bug")

    app.add_api_route("/broken", broken)
    app.router.routes.insert(0, app.router.routes.pop())  # before the static files' catch-all
    with TestClient(app, raise_server_exceptions=False) as c:
        r = c.get("/broken")
        assert r.status_code == 500 and r.headers["content-type"] == "application/json"
        assert r.json() == {"detail": "internal server error: the server's log says what went "
                                      "wrong"}
        assert "a bug" not in r.text
        assert r.headers["x-content-type-options"] == "nosniff"
        assert "default-src 'self'" in r.headers["content-security-policy"]
    with TestClient(app) as c, pytest.raises(RuntimeError, match="a bug"):
        c.get("/broken")  # raised on past the answer: the server logs its traceback

"""Property-based fuzzing of the REST API from its own OpenAPI schema (schemathesis).

Every operation gets up to 25 generated requests (valid and invalid ones), in-process over ASGI
on a real SQLite file, and up to :data:`PG_EXAMPLES` more on a database of a real PostgreSQL
server (:mod:`tests.postgres_support`), which refuses what SQLite takes (a NUL in a path id was
a 500 there only). Properties: no 5xx, and every 4xx is JSON with a non-empty ``detail``.
Most requests are sent with the path ids and the token of a real session that has a query
waiting, so they get past authentication into the handlers; the others keep their generated ids.
Long polls (``GET /query?wait=``, ``next/replay.viser?max_wait=``) are cut to a tenth of a
second: this app computes no query, so a generated wait would only be waited out (at half a
second, the waits were most of the fuzzing's time).

The app under test runs without the learning worker, so generated sessions are stored but no
posterior is ever computed for them.
"""

from __future__ import annotations

import atexit
import contextlib
import shutil
import tempfile
import zlib
from collections.abc import Iterator
from dataclasses import fields
from pathlib import Path
from typing import Any
from urllib.parse import quote, unquote

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from schemathesis.python.asgi import shutdown_lifespans

from app.main import create_app
from app.settings import Settings
from core.learner import LearnerConfig
from tests.sessions_support import BACKEND_URLS, client, current_query, new_session

ADMIN = "fuzz-admin-" + "z" * 24
_DIR = Path(tempfile.mkdtemp(prefix="tpq-fuzz-"))
atexit.register(shutil.rmtree, _DIR, ignore_errors=True)
_URL = f"sqlite:///{_DIR / 'tpq.sqlite3'}"

# the fuzzer creates sessions as fast as it can, on purpose: no per-client creation limit
app = create_app(Settings(data_dir=_DIR, database_url=_URL, admin_token=ADMIN, run_worker=False,
                          session_rate=0))
schema = schemathesis.openapi.from_asgi("/openapi.json", app)
#: query parameters that hold a request open, and the longest wait let through
_WAITS, _MAX_WAIT = ("wait", "max_wait"), 0.1


def _real(data_dir: Path) -> dict[str, Any]:
    """A session of the database of ``data_dir`` with its first query computed (by a worker
    app), a study and a participant."""
    with client(data_dir, admin_token=ADMIN) as c:
        sid, headers, _ = new_session(c)
        query = current_query(c, sid, headers)
        study = c.post("/api/v1/studies", headers={"Authorization": f"Bearer {ADMIN}"}, json={
            "name": "fuzzed", "domain": "mountain_car", "conditions": [{"selector": "random"}],
            "participants_per_condition": 1000, "max_queries": 3, "practice_queries": 1,
            "check_rate": 0.5}).json()
        joined = c.get(f"/studies/{study['id']}/join", follow_redirects=False)
        pid, token = joined.headers["location"].removeprefix("/participate/").split("#token=")
    return {"session_id": sid, "query_id": query["id"], "headers": headers,
            "study_id": study["id"], "participant_id": pid,
            "participant_headers": {"Authorization": f"Bearer {unquote(token)}"}}


@pytest.fixture(scope="module")
def real() -> dict[str, Any]:
    """The SQLite app's real ids (the same file: ``db_url(_DIR) == _URL``)."""
    return _real(_DIR)


@pytest.fixture(scope="module")
def on_postgresql(postgres: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Any]:
    """The app over a fresh PostgreSQL database and its real ids."""
    data = tmp_path_factory.mktemp("fuzz-pg")
    BACKEND_URLS[data] = postgres.new_database()
    pg_app = create_app(Settings(data_dir=data, database_url=BACKEND_URLS[data],
                                 admin_token=ADMIN, run_worker=False, session_rate=0))
    try:
        yield pg_app, _real(data)
    finally:
        # schemathesis keeps the app's lifespan open for the process: end it while the
        # database server still runs
        shutdown_lifespans()
        BACKEND_URLS.pop(data, None)


def _use_real(case: Any) -> bool:
    """Two cases in three get the real ids (a deterministic choice, so failures replay)."""
    key = repr(sorted(case.path_parameters.items())) + repr(case.query)
    return zlib.crc32(key.encode()) % 3 != 0


_FUZZ_SETTINGS = dict(deadline=None, suppress_health_check=[
    HealthCheck.too_slow, HealthCheck.filter_too_much, HealthCheck.function_scoped_fixture])
#: generated requests per operation on PostgreSQL (12 took 93 s here; 10 with the property
#: test at the end, 163 s at a load average of 11 on 2 cores)
PG_EXAMPLES = 10


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=25, **_FUZZ_SETTINGS)
def test_no_server_errors_and_every_4xx_says_why(case, real):
    _check(case, real)


@pytest.mark.slow
@schema.parametrize()
@settings(max_examples=PG_EXAMPLES, **_FUZZ_SETTINGS)
def test_no_server_errors_and_every_4xx_says_why_on_postgresql(case, on_postgresql):
    pg_app, pg_real = on_postgresql
    _check(case, pg_real, app=pg_app)


def _check(case: Any, real: dict[str, Any], **call: Any) -> None:
    """Send ``case`` (with ``real``'s ids and tokens mostly, see the module docstring) and
    check the properties; ``call``: to :meth:`case.call` (``app=``: another app than the
    schema's)."""
    headers = dict(real["headers"])
    if case.path.startswith("/api/v1/studies"):
        headers = {"Authorization": f"Bearer {ADMIN}"}
    elif case.path.startswith("/api/v1/participants"):
        headers = dict(real["participant_headers"])
    if case.path_parameters is not None and _use_real(case) and case.method != "DELETE":
        for name in ("session_id", "query_id", "study_id", "participant_id"):
            if name in case.path_parameters:
                case.path_parameters[name] = real[name]
    elif case.path == "/api/v1/sessions" and case.method == "GET":
        headers = {"Authorization": f"Bearer {ADMIN}"}
    for name in _WAITS:
        value = (case.query or {}).get(name)
        try:  # generated as a number or as its text
            too_long = not isinstance(value, bool) and float(value) > _MAX_WAIT
        except (TypeError, ValueError):
            too_long = False
        # the next replay waits 30 minutes when max_wait is not given
        if too_long or (value is None and name == "max_wait" and case.path.endswith("/next/replay.viser")):
            case.query = {**(case.query or {}), name: _MAX_WAIT}
    response = case.call(headers=headers, **call)
    # replays are binary .viser recordings: decode what is shown leniently
    shown = response.content[:500].decode("utf-8", "replace")
    where = f"{case.method} {case.formatted_path} -> {response.status_code}: {shown}"
    if case.path == "/api/v1/health" and response.status_code == 503:
        # the fuzzed app runs no learner: degraded, which ?strict=true answers with 503
        assert response.json()["status"] == "degraded", where
        return
    assert response.status_code < 500, where
    if 400 <= response.status_code < 500:
        body = response.json()
        assert isinstance(body, dict) and body.get("detail"), where


# ---- what the fuzzing above found, and a sharper generator for the same class ---------------

_LEARNER_FIELDS = sorted(f.name for f in fields(LearnerConfig))
_setting_values = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**80), max_value=2**80),
    st.floats(allow_nan=False, allow_infinity=False),
)


@given(st.dictionaries(st.sampled_from(_LEARNER_FIELDS), _setting_values, max_size=4))
@settings(max_examples=60, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
def test_any_learner_settings_get_201_or_a_422_that_names_the_setting(real, values):
    # the schema's `settings` is an open dict, so schemathesis rarely hits real setting names
    body = {"domain": "mountain_car", "max_queries": 1, "settings": values}
    response = schema["/api/v1/sessions"]["POST"].Case(body=body, media_type="application/json").call()
    assert response.status_code in (201, 422), response.text[:500]
    if response.status_code == 422:
        assert any(name in response.text for name in values), response.text[:500]


@pytest.mark.parametrize(
    ("path", "params", "body"),
    [
        ("/api/v1/sessions/{session_id}/queries/{query_id}/answer",
         {"query_id": 2**70}, {"choice": "A", "response_ms": 1}),  # an OverflowError if unbounded
        ("/api/v1/sessions", {}, {"domain": "mountain_car", "settings": {"n_chains": 10**30}}),
    ],
    ids=["huge-query-id", "huge-int-setting"],
)
def test_ints_beyond_64_bits_in_a_path_or_a_setting_are_422(real, path, params, body):
    op = schema[path]["POST"]
    if params:
        params = {"session_id": real["session_id"]} | params
    case = op.Case(path_parameters=params or None, body=body, media_type="application/json")
    r = case.call(headers=real["headers"])
    assert r.status_code == 422 and r.json()["detail"], r.text


@pytest.fixture(scope="module")
def on_both(postgres: Any, tmp_path_factory: pytest.TempPathFactory) -> Iterator[list[Any]]:
    """A TestClient of the app over SQLite and one over PostgreSQL, each with an open study."""
    with contextlib.ExitStack() as stack:
        out = []
        for name in ("sqlite", "postgresql"):
            data = tmp_path_factory.mktemp(f"fuzz-both-{name}")
            if name == "postgresql":
                BACKEND_URLS[data] = postgres.new_database()
                stack.callback(BACKEND_URLS.pop, data, None)
            # no join limits: both apps must see every request (the two buckets would empty
            # at different requests, where one app's join made a participant and the other's not)
            c = stack.enter_context(client(data, admin_token=ADMIN, run_worker=False,
                                           session_rate=0, join_rate=0, study_join_rate=0))
            r = c.post("/api/v1/studies", headers={"Authorization": f"Bearer {ADMIN}"},
                       json=_STUDY)
            assert r.status_code == 201, r.text
            out.append((c, r.json()["id"]))
        yield out


_STUDY = {"name": "fuzzed", "domain": "mountain_car", "conditions": [{"selector": "random"}],
          "participants_per_condition": 10_000, "max_queries": 2}


def _text_requests(c: Any, study: str, text: str, raw: bytes) -> list[Any]:
    """``text`` as a path id, a study's name and a pid; ``raw`` percent-encoded as a pid and
    as a panel parameter's name (the schema's fuzzing above rarely draws a NUL, and never
    bytes that are not UTF-8, and never reaches the join link, which is not in the schema)."""
    ident, encoded = quote(text, safe=""), "".join(f"%{b:02X}" for b in raw)
    admin = {"Authorization": f"Bearer {ADMIN}"}
    return [
        c.get(f"/api/v1/sessions/{ident}/query", headers=admin),
        c.get(f"/api/v1/participants/{ident}", headers={"Authorization": "Bearer x"}),
        c.get(f"/api/v1/studies/{ident}", headers=admin),
        c.get(f"/studies/{ident}/join", follow_redirects=False),
        c.get(f"/studies/{study}/join?pid={quote(text, safe='')}", follow_redirects=False),
        c.get(f"/studies/{study}/join?pid={encoded}", follow_redirects=False),
        c.get(f"/studies/{study}/join?pid=p&{encoded}x=1", follow_redirects=False),
        c.post("/api/v1/studies", headers=admin, json=_STUDY | {"name": text or "-"}),
    ]


@pytest.mark.slow
@given(text=st.text(max_size=8), raw=st.binary(max_size=6))
@settings(max_examples=30, deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
def test_any_text_or_bytes_in_a_url_or_a_name_get_the_same_answer_on_both_databases(
        on_both, text, raw):
    """Unchecked, a NUL in an id, a pid or a study's name would be a 500 on PostgreSQL and a 404
    or a 303 (stored) on SQLite."""
    answers = [[(r.status_code, r.headers.get("content-type", "").split(";")[0])
                for r in _text_requests(c, study, text, raw)] for c, study in on_both]
    assert answers[0] == answers[1], (text, raw, answers)
    assert all(status < 500 for status, _ in answers[0]), (text, raw, answers)

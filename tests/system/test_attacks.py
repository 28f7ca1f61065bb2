"""Attacks on the web app: what a hostile or careless client sends, and what the app promises
in return (``docs/security.md``).

- input: any bad body gets a 4xx that encodes (lone surrogates, bytes that are not UTF-8, deep
  nesting) and echoes long values cut short; the keep-alive connection survives it.
- headers: every response has the security headers and a Content-Security-Policy; the docs
  load nothing from another host; in a real browser, no page breaks the policy.
- limits: creating sessions beyond a client's rate or the cap of active sessions gets 429 with
  ``Retry-After``, writes nothing, and is accepted again once the limit allows it.
- what the databases cannot hold: a NUL or bytes that are not
  UTF-8 in a path, a query parameter (a pid, a panel's parameter) or a header, and a NUL in a
  body's text, get the same 422 naming the parameter on SQLite and on PostgreSQL, store
  nothing, and leave the keep-alive connection open.
- spreadsheets: no cell of a CSV that tpq writes is read as a formula (an external id or a
  study name of ``=HYPERLINK(…)``), and numbers stay numbers.
"""

from __future__ import annotations

import csv
import http.client
import io
import json
import os
import re
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text

from app.api.errors import ECHO_CHARS, MESSAGE_CHARS, safe_echo, safe_message, safe_text
from app.api.ratelimit import TokenBuckets
from app.experiments.report import combine
from app.experiments.spreadsheet import csv_dict_writer, safe_cell
from app.experiments.tasks import CSV_HEADER, ExperimentSpec, task_csv, task_path
from app.sessions.storable import value_problem
from app.settings import (
    DEFAULT_JOIN_BURST,
    DEFAULT_JOIN_EXPIRE_S,
    DEFAULT_JOIN_RATE,
    DEFAULT_MAX_ACTIVE_SESSIONS,
    DEFAULT_SESSION_BURST,
    DEFAULT_SESSION_RATE,
    DEFAULT_STUDY_JOIN_BURST,
    DEFAULT_STUDY_JOIN_RATE,
    Settings,
)
from app.studies.simulate import simulate_participant
from tests.server_support import Server
from tests.sessions_support import (
    TINY,
    answer,
    client,
    current_query,
    db_url,
    finished,
    new_session,
)

API = "/api/v1/sessions"
JSON = {"content-type": "application/json"}
LONG = 10_000


@pytest.fixture
def c(tmp_path):
    with client(tmp_path, run_worker=False) as c:
        yield c


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    """``tpq serve`` under uvicorn, as deployed (the reset connection showed only there)."""
    data = tmp_path_factory.mktemp("tpq-attacks")
    srv = Server(data / "tpq.sqlite3", data / "server.log", workers=0,
                 env={"TPQ_DATA_DIR": str(data)})
    srv.start()
    try:
        yield srv
    finally:
        srv.stop()


# ---- input: bad bodies get a 4xx that encodes ------------------------------------------------

#: raw bodies of POST /api/v1/sessions, each bad in a way that an unchecked server answers
#: with a 500
_BAD_SESSION_BODIES = {
    "surrogate-domain": b'{"domain": "\\ud800"}',
    "surrogate-selector": b'{"domain": "mountain_car", "selector": "\\udfff"}',
    "surrogate-expert": b'{"domain": "mountain_car", "expert": "\\ud800"}',
    "surrogate-noise": b'{"domain": "mountain_car", "expert_noise": "\\ud800x"}',
    "surrogate-settings-key": b'{"domain": "mountain_car", "settings": {"\\ud800": 1}}',
    "surrogate-extra-key": b'{"domain": "mountain_car", "\\udbff": 1}',
    "surrogate-body": b'"\\ud800"',
    "deep-nesting": b'{"domain": "mountain_car", "settings": ' + b"[" * 900 + b"]" * 900 + b"}",
}


def _post_raw(conn: http.client.HTTPConnection, path: str, body: bytes,
              headers: dict[str, str]) -> tuple[int, bytes, dict[str, str]]:
    conn.request("POST", path, body=body, headers=headers)
    r = conn.getresponse()
    return r.status, r.read(), {k.lower(): v for k, v in r.getheaders()}


@pytest.mark.parametrize("body", _BAD_SESSION_BODIES.values(), ids=_BAD_SESSION_BODIES.keys())
def test_bad_bodies_get_a_4xx_that_encodes(c, body):
    r = c.post(API, content=body, headers=JSON)
    assert 400 <= r.status_code < 500, r.text[:300]
    assert r.json()["detail"]


def test_bytes_that_are_not_utf8_get_a_422(c):
    r = c.post(API, content=b"\xff\xfe{", headers={"content-type": "text/plain"})
    assert r.status_code == 422
    assert r.json()["detail"][0]["input"] == "\\xff\\xfe{"


def test_a_surrogate_is_echoed_escaped(c):
    r = c.post(API, content=_BAD_SESSION_BODIES["surrogate-domain"], headers=JSON)
    assert r.status_code == 422
    error = r.json()["detail"][0]
    assert error["loc"] == ["body", "domain"] and error["input"] == "\\ud800"
    assert "unknown domain '\\ud800'" in error["msg"]


def test_a_surrogate_in_an_answer_is_a_422(c):
    sid, h, _ = new_session(c)
    r = c.post(f"{API}/{sid}/queries/1/answer", headers=h | JSON,
               content=b'{"choice": "\\ud800", "response_ms": 1}')
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "choice"]


def test_the_connection_survives_every_bad_body(server):
    """Over one keep-alive connection to uvicorn: each bad body gets its 4xx and the next request
    goes over the same socket (a 500 from the error handler closed it)."""
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=30)
    try:
        conn.connect()
        local = conn.sock.getsockname()
        for name, body in _BAD_SESSION_BODIES.items():
            status, text, headers = _post_raw(conn, API, body, JSON)
            assert 400 <= status < 500, (name, status, text[:300])
            assert json.loads(text)["detail"], name
            assert headers.get("connection", "").lower() != "close", name
            conn.request("GET", "/api/v1/health")
            health = conn.getresponse()
            assert health.status == 200 and json.loads(health.read())["status"] == "ok", name
            assert conn.sock is not None and conn.sock.getsockname() == local, name
    finally:
        conn.close()


# ---- input: long values are echoed cut short -------------------------------------------------


def _longest_string(value) -> int:
    if isinstance(value, str):
        return len(value)
    if isinstance(value, dict):
        return max([0, *map(_longest_string, value), *map(_longest_string, value.values())])
    if isinstance(value, list):
        return max([0, *map(_longest_string, value)])
    return 0


def test_a_long_path_id_is_echoed_cut(c):
    r = c.get(f"{API}/{'x' * LONG}", headers={"Authorization": "Bearer t"})
    assert r.status_code == 404
    detail = r.json()["detail"]
    assert detail.startswith("no session 'xxx") and f"[{LONG} characters, cut]" in detail
    assert len(detail) < ECHO_CHARS + 100


@pytest.mark.parametrize("body", [
    {"domain": "d" * LONG},
    {"domain": "mountain_car", "selector": "s" * LONG},
    {"domain": "mountain_car", "settings": {"k" * LONG: 1}},
    {"domain": "mountain_car", "e" * LONG: 1},
    {"domain": "mountain_car", "seed": "9" * LONG},
], ids=["domain", "selector", "settings-key", "extra-key", "seed"])
def test_long_bad_values_are_echoed_cut_with_their_length(c, body):
    r = c.post(API, json=body)
    assert r.status_code == 422
    assert len(r.content) < 4 * ECHO_CHARS + 2000, len(r.content)
    assert f"[{LONG} characters, cut]" in r.text
    for error in r.json()["detail"]:
        assert _longest_string({k: v for k, v in error.items() if k not in ("msg", "ctx")}) \
            <= ECHO_CHARS + 30
        assert len(error["msg"]) <= MESSAGE_CHARS + 30


def test_a_long_value_keeps_the_rest_of_its_message(c):
    r = c.post(API, json={"domain": "d" * LONG})
    msg = r.json()["detail"][0]["msg"]
    assert msg.startswith("Value error, unknown domain 'ddd") and "known domains: mountain_car" in msg


def test_safe_echo():
    assert safe_echo({"a": [1, 2.5, None, True]}) == {"a": [1, 2.5, None, True]}
    assert safe_echo([float("nan"), float("inf"), -float("inf")]) == ["nan", "inf", "-inf"]
    assert safe_echo("\ud800a\U0001f600") == "\\ud800a\U0001f600"
    assert safe_echo({"\udfff": b"\xff"}) == {"\\udfff": "\\xff"}
    assert safe_echo(ValueError("bad \ud800")) == "bad \\ud800"
    assert safe_echo("x" * 300) == "x" * ECHO_CHARS + "…[300 characters, cut]"
    assert safe_echo(10**300) == safe_text(str(10**300))
    assert safe_echo(list(range(25)))[-1] == "…[5 more items, cut]"
    assert safe_echo({str(i): i for i in range(25)})["…"] == "5 more keys, cut"
    deep: list = []
    for _ in range(50):
        deep = [deep]
    json.dumps(safe_echo(deep), ensure_ascii=False).encode("utf-8")
    long = "v" * 500
    assert safe_message(f"bad {long!r}; known: a, b", [long]) == \
        f"bad 'v{'v' * (ECHO_CHARS - 1)}…[500 characters, cut]'; known: a, b"
    assert len(safe_message("m" * 5000)) == MESSAGE_CHARS + len("…[5000 characters, cut]")


def test_error_bodies_still_name_the_bad_value(c):
    r = c.post(API, content=b'{"domain": "mountain_car", "settings": {"n_chains": NaN}}',
               headers=JSON)
    assert r.status_code == 422 and "n_chains" in r.text and '"input":"nan"' in r.text
    r = c.post(API, json={"domain": "nope"})
    assert r.json()["detail"][0]["input"] == "nope"


def test_unknown_paths_and_methods_are_json_4xx(c):
    assert c.get("/no-such-page").status_code == 404
    r = c.put(API)
    assert r.status_code == 405 and r.json()["detail"] and "allow" in r.headers



# ---- headers: every response, and a Content-Security-Policy that allows only what is used ----

#: every response gets these (app.api.headers.STATIC_HEADERS)
_HEADERS = {
    "x-content-type-options": "nosniff",
    "x-frame-options": "SAMEORIGIN",
    "referrer-policy": "no-referrer",
    "cross-origin-opener-policy": "same-origin",
}


def _csp(value: str) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for part in value.split(";"):
        name, *sources = part.split()
        out[name] = sources
    return out


def _requests(c, sid, h):
    yield "page", c.get("/")
    yield "session page", c.get("/sessions/x")
    yield "viser client", c.get("/viser-client/index.html")
    yield "docs", c.get("/docs")
    yield "docs asset", c.get("/docs-assets/swagger-ui-bundle.js")
    yield "api", c.get(f"{API}/{sid}", headers=h)
    yield "api 404", c.get(f"{API}/nope", headers=h)
    yield "api 422", c.post(API, json={"domain": "nope"})
    yield "api 401", c.get(f"{API}/{sid}")
    yield "api 405", c.put(API)
    yield "static 404", c.get("/no-such-file.js")
    yield "413", c.post(API, content=b"x" * 70_000, headers=JSON)


def test_every_response_has_the_security_headers(c):
    sid, h, _ = new_session(c)
    for what, r in _requests(c, sid, h):
        for name, value in _HEADERS.items():
            assert r.headers.get(name) == value, (what, r.status_code, name, r.headers)
        assert "camera=()" in r.headers.get("permissions-policy", ""), what
        csp = _csp(r.headers["content-security-policy"])
        assert csp["default-src"] == ["'self'"], what
        assert csp["frame-ancestors"] == ["'self'"], what
        assert csp["object-src"] == ["'none'"], what
        assert csp["base-uri"] == ["'self'"] and csp["form-action"] == ["'self'"], what
        # no page may run inline script by 'unsafe-inline': every inline script has its hash
        assert "'unsafe-inline'" not in csp.get("script-src", []), what


def test_only_the_viser_client_has_its_extra_sources(c):
    page = _csp(c.get("/").headers["content-security-policy"])
    assert "script-src" not in page  # default-src 'self': the page runs no inline script
    viser = _csp(c.get("/viser-client/").headers["content-security-policy"])
    assert "'wasm-unsafe-eval'" in viser["script-src"]
    assert viser["connect-src"] == ["'self'", "data:"]
    assert viser["img-src"] == ["'self'", "data:", "blob:"]  # an image node's frames
    assert "blob:" not in page.get("img-src", [])


def test_inline_scripts_are_allowed_by_their_hashes(c):
    from app.api.inline import inline_scripts, source_hash, viser_client_payload
    from app.api.routes.replays import VISER_CLIENT_DIR

    docs = c.get("/docs")
    scripts = inline_scripts(docs.text)
    assert scripts, "the docs page has its init script inline"
    allowed = _csp(docs.headers["content-security-policy"])["script-src"]
    assert all(source_hash(text) in allowed for _, text in scripts)

    r = c.get("/viser-client/index.html")
    bootstrap, style, code = viser_client_payload(r.text)  # unpacks with the installed viser
    assert r.text == (VISER_CLIENT_DIR / "index.html").read_text(encoding="utf-8")
    assert "mantine" in style and len(code) > 100_000
    allowed = _csp(r.headers["content-security-policy"])["script-src"]
    assert source_hash(bootstrap) in allowed and source_hash(code) in allowed


def test_the_docs_load_nothing_from_another_host(c):
    r = c.get("/docs")
    assert r.status_code == 200 and "SwaggerUIBundle" in r.text
    urls = re.findall(r'(?:src|href)="([^"]+)"', r.text)
    assert urls and all(u.startswith("/") and not u.startswith("//") for u in urls), urls
    assert "http://" not in r.text and "https://" not in r.text
    for url in urls:
        assert c.get(url).status_code == 200, url
    assert c.get("/redoc").status_code == 404  # ReDoc would load from a CDN: not served


# ---- headers, in a real browser (Debian's chromium) ------------------------------------------

CHROMIUM = "/usr/bin/chromium"
needs_chromium = pytest.mark.skipif(not os.path.exists(CHROMIUM),
                                    reason=f"{CHROMIUM} is missing (scripts/test.sh installs it)")
#: every frame reports each policy violation to the console, where the test collects it
_REPORT_VIOLATIONS = """document.addEventListener('securitypolicyviolation', e =>
  console.error(`CSP violation: ${e.violatedDirective} blocked ${e.blockedURI} in ${location.href}`));"""


@pytest.fixture(scope="module")
def chromium() -> Iterator[Any]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM,
                              args=["--no-sandbox", "--disable-gpu", "--no-first-run",
                                    "--disable-background-networking", "--disable-sync",
                                    "--disable-component-update"])
        yield b
        b.close()


@pytest.fixture
def watched(chromium: Any) -> Iterator[tuple[Any, dict[str, list[str]]]]:
    """A page whose policy violations, uncaught errors (in any of its frames) and requests to
    any host but 127.0.0.1 (refused) are collected."""
    seen: dict[str, list[str]] = {"violations": [], "errors": [], "foreign": []}
    ctx = chromium.new_context(viewport={"width": 1200, "height": 1000})
    ctx.add_init_script(_REPORT_VIOLATIONS)

    def route(r: Any) -> None:
        url = r.request.url
        if url.startswith(("data:", "blob:")) or urlsplit(url).hostname == "127.0.0.1":
            r.continue_()
        else:
            seen["foreign"].append(url)
            r.abort()

    ctx.route("**/*", route)
    page = ctx.new_page()
    page.on("console", lambda m: seen["violations"].append(m.text[:300])
            if "Content Security Policy" in m.text or "CSP violation" in m.text else None)
    page.on("pageerror", lambda e: seen["errors"].append(str(e)[:300]))
    yield page, seen
    ctx.close()


def _painted(png: bytes) -> bool:
    """The replay shows more than its blank background."""
    from PIL import Image

    img = np.asarray(Image.open(io.BytesIO(png)).convert("L")).astype(float)
    return bool((img < 128).mean() > 0.002)


def _wait_painted(locator: Any, timeout_s: float = 60.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not _painted(locator.screenshot()):
        assert time.monotonic() < deadline, "the replay never drew"
        time.sleep(0.2)


def _wait_query(page: Any, old: str | None) -> str:
    page.wait_for_function(
        "old => { const f = document.getElementById('replay');"
        " return f.dataset.queryId && f.dataset.queryId !== old"
        " && !document.getElementById('btn-a').disabled; }", arg=old, timeout=120000)
    return page.locator("#replay").get_attribute("data-query-id")


@pytest.mark.browser
@needs_chromium
def test_the_docs_render_from_this_server_alone(server, watched):
    page, seen = watched
    page.goto(server.url + "/docs")
    page.wait_for_selector(".opblock-summary-path", timeout=30000)
    paths = page.locator(".opblock-summary-path").all_inner_texts()
    assert "/api/v1/sessions" in paths and "/api/v1/sessions/{session_id}" in paths, paths
    assert seen == {"violations": [], "errors": [], "foreign": []}


@pytest.mark.browser
@needs_chromium
def test_a_session_in_the_page_breaks_no_policy(server, watched):
    """The page, its replay frames (the viser client) and the learned policy's frame, under
    their policies: the replays draw, and nothing is refused or thrown."""
    page, seen = watched
    page.goto(server.url + "/")
    page.check("input[name=domain][value=mountain_car]")
    page.fill("input[name=max_queries]", "5")
    page.click("#start-form button[type=submit]")
    q = _wait_query(page, None)
    _wait_painted(page.locator("#replay"))
    page.keyboard.press("ArrowRight")
    q = _wait_query(page, q)
    _wait_painted(page.locator("#replay"))
    page.click("#learned summary")
    page.frame_locator("#policy-frame").locator("canvas").first.wait_for(timeout=60000)
    _wait_painted(page.locator("#policy-frame"))
    page.wait_for_timeout(1000)
    assert seen == {"violations": [], "errors": [], "foreign": []}


# ---- limits on creating sessions --------------------------------------------------------------


def _session_count(tmp_path) -> int:
    e = create_engine(db_url(tmp_path))
    try:
        with e.connect() as conn:
            return int(conn.execute(text("SELECT COUNT(*) FROM sessions")).scalar())
    finally:
        e.dispose()


_SMALL = {"domain": "mountain_car", "selector": "random", "seed": 1, "max_queries": 1,
          "settings": TINY}


def test_a_burst_beyond_the_rate_gets_429_then_is_accepted_after_the_wait(tmp_path):
    with client(tmp_path, run_worker=False, session_rate=60, session_burst=3,
                max_active_sessions=0) as c:
        for _ in range(3):
            assert c.post(API, json=_SMALL).status_code == 201
        r = c.post(API, json=_SMALL)
        assert r.status_code == 429
        assert r.headers["retry-after"] == "1"
        detail = r.json()["detail"]
        assert "at most 3 at once and 60 a minute" in detail and "TPQ_SESSION_RATE" in detail
        assert _session_count(tmp_path) == 3  # nothing written
        # another address has its own bucket
        other = TestClient(c.app, client=("192.0.2.7", 50000))
        assert other.post(API, json=_SMALL).status_code == 201
        time.sleep(int(r.headers["retry-after"]))
        assert c.post(API, json=_SMALL).status_code == 201
        assert c.post(API, json=_SMALL).status_code == 429
        assert _session_count(tmp_path) == 5


def test_the_active_cap_refuses_until_a_session_is_deleted(tmp_path):
    with client(tmp_path, run_worker=False, session_rate=0, max_active_sessions=2) as c:
        ids = [new_session(c, **_SMALL) for _ in range(2)]
        r = c.post(API, json=_SMALL)
        assert r.status_code == 429 and r.headers["retry-after"] == "60"
        assert "TPQ_MAX_ACTIVE_SESSIONS" in r.json()["detail"] and "is 2" in r.json()["detail"]
        assert _session_count(tmp_path) == 2  # nothing written
        sid, h, _ = ids[0]
        assert c.delete(f"{API}/{sid}", headers=h).status_code == 204
        assert c.post(API, json=_SMALL).status_code == 201
        assert c.post(API, json=_SMALL).status_code == 429


def test_the_active_cap_accepts_again_once_a_session_has_finished(tmp_path):
    # a person's session: it stays active until answered (an automated one could finish
    # before the second request, which would then get 201)
    with client(tmp_path, session_rate=0, max_active_sessions=1) as c:
        sid, h, _ = new_session(c, **_SMALL)
        assert c.post(API, json=_SMALL).status_code == 429
        answer(c, sid, h, current_query(c, sid, h)["id"], "A")
        assert finished(c, sid, h)["status"] == "finished"
        assert c.post(API, json=_SMALL).status_code == 201


def test_by_default_a_flood_from_one_client_is_cut_at_the_burst(tmp_path):
    """The attack: 300 creations at once from one client; only the burst is accepted."""
    with client(tmp_path, run_worker=False) as c:
        codes = [c.post(API, json=_SMALL).status_code for _ in range(300)]
    accepted = codes.count(201)
    assert DEFAULT_SESSION_BURST <= accepted <= DEFAULT_SESSION_BURST + 5, accepted
    assert set(codes) == {201, 429} and codes[:DEFAULT_SESSION_BURST] == [201] * DEFAULT_SESSION_BURST
    assert _session_count(tmp_path) == accepted


def test_the_429_is_in_the_schema(c):
    responses = c.get("/openapi.json").json()["paths"][API]["post"]["responses"]
    assert "429" in responses


def test_limits_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TPQ_MAX_ACTIVE_SESSIONS", "5")
    monkeypatch.setenv("TPQ_SESSION_RATE", "2.5")
    monkeypatch.setenv("TPQ_SESSION_BURST", "4")
    s = Settings.from_env(data_dir=tmp_path)
    assert (s.max_active_sessions, s.session_rate, s.session_burst) == (5, 2.5, 4)
    defaults = Settings(data_dir=tmp_path)
    assert (defaults.max_active_sessions, defaults.session_rate, defaults.session_burst) == (
        DEFAULT_MAX_ACTIVE_SESSIONS, DEFAULT_SESSION_RATE, DEFAULT_SESSION_BURST)
    monkeypatch.setenv("TPQ_SESSION_BURST", "many")
    with pytest.raises(ValueError, match="TPQ_SESSION_BURST must be an integer"):
        Settings.from_env(data_dir=tmp_path)
    for bad in ({"session_burst": 0}, {"session_rate": -1.0}, {"max_active_sessions": -1},
                {"session_rate": float("nan")}):
        with pytest.raises(ValueError):
            Settings(data_dir=tmp_path, **bad)


def test_token_buckets():
    now = [0.0]
    b = TokenBuckets(per_minute=30, burst=2, max_keys=2, clock=lambda: now[0])
    assert [b.take("a"), b.take("a")] == [0.0, 0.0]
    assert b.take("a") == pytest.approx(2.0)  # 30 a minute: a token every 2 s
    assert b.take("b") == 0.0  # its own bucket
    now[0] = 1.0
    assert b.take("a") == pytest.approx(1.0)
    now[0] = 2.0
    assert b.take("a") == 0.0 and b.take("a") == pytest.approx(2.0)
    now[0] = 100.0
    assert [b.take("a"), b.take("a"), b.take("a") > 0] == [0.0, 0.0, True]  # refilled to 2 only
    b.take("c")  # a third key: the least recently used ("b") is forgotten
    assert set(b._buckets) == {"a", "c"}


# ---- what the databases cannot hold: the same 422 on SQLite and PostgreSQL ------------------

ADMIN = "attacks-admin-token-0123456789abcdef"
ADMIN_H = {"Authorization": f"Bearer {ADMIN}"}
both_backends = pytest.mark.parametrize("backend", ["sqlite", "postgresql"], indirect=True)
_STUDY = {"name": "edge", "domain": "mountain_car", "conditions": [{"selector": "random"}],
          "participants_per_condition": 50, "max_queries": 2}
_NUL = "contains a NUL character"
_NOT_UTF8 = "is not UTF-8 text"

#: (method, URL with {study} for a real study's id, the 422's loc, words of its message); none
#: is authenticated, as an outsider sends them (the replays' are signed links)
_BAD_URLS = [
    ("GET", "/api/v1/sessions/a%00b", ["path", "session_id"], _NUL),
    ("GET", "/api/v1/sessions/a%00b/query", ["path", "session_id"], _NUL),
    ("POST", "/api/v1/sessions/a%00b/queries/1/answer", ["path", "session_id"], _NUL),
    ("GET", "/api/v1/sessions/a%00b/queries/1/replay.viser?exp=1&sig=x",
     ["path", "session_id"], _NUL),
    ("GET", "/api/v1/sessions/a%00b/policy/replay.viser?exp=1&sig=x", ["path", "session_id"], _NUL),
    ("GET", "/api/v1/sessions/%ED%A0%80", ["path", "session_id"], _NOT_UTF8),  # a surrogate
    ("GET", "/api/v1/participants/a%00b", ["path", "participant_id"], _NUL),
    ("GET", "/api/v1/participants/a%00b/trials/0/replay.viser?exp=1&sig=x",
     ["path", "participant_id"], _NUL),
    ("GET", "/api/v1/participants/%FF/step", ["path", "participant_id"], _NOT_UTF8),
    ("GET", "/api/v1/studies/a%00b", ["path", "study_id"], _NUL),
    ("GET", "/studies/a%00b/join", ["path", "study_id"], _NUL),
    ("GET", "/studies/a%FFb/join", ["path", "study_id"], _NOT_UTF8),
    ("GET", "/participate/a%00b", ["path", "participant_id"], _NUL),
    ("GET", "/studies/{study}/join?pid=a%00b", ["query", "pid"], _NUL),
    ("GET", "/studies/{study}/join?PROLIFIC_PID=%00", ["query", "PROLIFIC_PID"], _NUL),
    ("GET", "/studies/{study}/join?pid=%FF%FE", ["query", "pid"], _NOT_UTF8),
    ("GET", "/studies/{study}/join?pid=%FE%FF", ["query", "pid"], _NOT_UTF8),
    ("GET", "/studies/{study}/join?pid=%C0%80", ["query", "pid"], _NOT_UTF8),  # an overlong NUL
    ("GET", "/studies/{study}/join?pid=%ED%A0%80", ["query", "pid"], _NOT_UTF8),
    ("GET", "/studies/{study}/join?pid=p1&SESSION_ID=s%00", ["query", "SESSION_ID"], _NUL),
    ("GET", "/studies/{study}/join?pid=p1&SESSION%00=1", ["query", "SESSION\x00"], _NUL),
    ("GET", "/studies/{study}/join?pid=p1&x=%FF", ["query", "x"], _NOT_UTF8),
    ("GET", "/api/v1/participants/x/step?wait=%00", ["query", "wait"], _NUL),
]

#: study fields that are text, each with a NUL
_BAD_STUDY_TEXTS = {"name": "a\x00b", "consent": "I agree\x00", "instructions": "\x00",
                    "completion_url": "https://example.org/done?cc=\x00{code}"}


def _counts(tmp_path) -> dict[str, int]:
    e = create_engine(db_url(tmp_path))
    try:
        with e.connect() as conn:
            return {t: int(conn.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar())
                    for t in ("studies", "participants", "sessions", "trials", "responses")}
    finally:
        e.dispose()


def _check_422(status: int, body: bytes, loc: list[str], words: str, what: str) -> None:
    assert status == 422, (what, status, body[:300])
    (error,) = json.loads(body)["detail"]
    assert error["loc"] == loc and words in error["msg"], (what, error)
    assert error["type"] == ("unstorable" if words == _NUL else "string_unicode"), (what, error)


@both_backends
def test_bad_urls_get_the_same_422_naming_the_parameter_and_store_nothing(tmp_path, backend):
    with client(tmp_path, run_worker=False, admin_token=ADMIN) as c:
        study = c.post("/api/v1/studies", headers=ADMIN_H, json=_STUDY).json()["id"]
        before = _counts(tmp_path)
        for method, url, loc, words in _BAD_URLS:
            url = url.format(study=study)
            r = c.request(method, url, json={"choice": "A", "response_ms": 1}
                          if method == "POST" else None)
            _check_422(r.status_code, r.content, loc, words, url)
        assert _counts(tmp_path) == before  # no participant, no session, nothing
        # the same ids, readable, are answered as ever
        assert c.get(f"/studies/{study}/join", params={"pid": "p1", "SESSION_ID": "s"},
                     follow_redirects=False).status_code == 303
        assert c.get("/api/v1/sessions/ab").status_code == 401


@both_backends
def test_a_nul_in_a_study_text_is_a_422_naming_the_field(tmp_path, backend):
    with client(tmp_path, run_worker=False, admin_token=ADMIN) as c:
        for field, value in _BAD_STUDY_TEXTS.items():
            r = c.post("/api/v1/studies", headers=ADMIN_H, json=_STUDY | {field: value})
            _check_422(r.status_code, r.content, ["body", field], _NUL, field)
        r = c.post("/api/v1/studies", headers=ADMIN_H, json=_STUDY | {"seed": 2**64})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "seed"]
        assert _counts(tmp_path)["studies"] == 0
        # text that is all right otherwise, stored as given on either database
        fine = "Ünïcödé ✓ \U0001f600 tab\tnew\nline"
        r = c.post("/api/v1/studies", headers=ADMIN_H, json=_STUDY | {"name": fine[:200]})
        assert r.status_code == 201 and r.json()["name"] == fine


def test_a_bad_join_link_in_a_browser_is_a_page_saying_so(c):
    r = c.get("/studies/x/join?pid=%FF%FE", headers={"accept": "text/html,*/*;q=0.8"})
    assert r.status_code == 422 and r.headers["content-type"].startswith("text/html")
    assert "This link is not valid" in r.text and "pid" in r.text and "UTF-8" in r.text
    assert r.headers["content-security-policy"]  # the page gets the security headers too
    api = c.get("/api/v1/sessions/a%00b", headers={"accept": "text/html"})
    assert api.status_code == 422 and api.json()["detail"][0]["loc"] == ["path", "session_id"]


def test_a_nul_cr_or_lf_in_a_header_is_a_422_naming_it(c):
    for value in ("Bearer a\x00b", "Bearer a\rb", "Bearer a\nb"):
        r = c.get("/api/v1/sessions/x", headers={"Authorization": value})
        assert r.status_code == 422, (value, r.text)
        assert r.json()["detail"][0]["loc"] == ["header", "authorization"]


def test_every_request_body_refuses_what_the_databases_cannot_hold(c):
    """Every body of the API is an :class:`app.sessions.schemas.RequestBody` (which refuses NUL, lone
    surrogates and integers beyond 64 bits in any field), so no new one can forget."""
    from app.sessions.schemas import RequestBody

    def subclasses(cls: type) -> set[str]:
        return {cls.__name__}.union(*(subclasses(k) for k in cls.__subclasses__()))

    bodies = set()
    for path, ops in c.get("/openapi.json").json()["paths"].items():
        for method, op in ops.items():
            for media in op.get("requestBody", {}).get("content", {}).values():
                bodies.add((f"{method.upper()} {path}", media["schema"]["$ref"].rsplit("/", 1)[-1]))
    assert len(bodies) >= 6, bodies
    assert {name for _, name in bodies} <= subclasses(RequestBody), bodies


def test_value_problem():
    assert value_problem({"a": ["ok", 1, 2.5, True, None, {"b": -(2**63)}]}) is None
    assert "NUL" in value_problem("a\x00")
    assert value_problem({"k": [0, "\ud800"]}).startswith("'k'[1] contains a lone surrogate")
    assert value_problem({"k": {"a\x00": 1}}).startswith("'k' has a key ('a\\x00') that")
    assert value_problem([2**63]).startswith("[0] is beyond 64 bits")


@both_backends
def test_the_connection_survives_every_bad_url_and_text(tmp_path, backend):
    """Over one keep-alive connection to ``tpq serve`` (uvicorn) on either database: each bad
    URL, header or study text gets its 422 and the next request goes over the same socket."""
    srv = Server(tmp_path / "tpq.sqlite3", tmp_path / "server.log", workers=0,
                 database=db_url(tmp_path),
                 env={"TPQ_DATA_DIR": str(tmp_path), "TPQ_ADMIN_TOKEN": ADMIN})
    srv.start()
    conn = http.client.HTTPConnection("127.0.0.1", srv.port, timeout=30)
    try:
        conn.connect()
        local = conn.sock.getsockname()
        status, body, _ = _post_raw(conn, "/api/v1/studies", json.dumps(_STUDY).encode(),
                                    JSON | ADMIN_H)
        assert status == 201, body
        study = json.loads(body)["id"]
        before = _counts(tmp_path)
        requests: list[tuple[str, str, bytes | None, list[str], str]] = [
            (m, url.format(study=study), b'{"choice": "A", "response_ms": 1}' if m == "POST"
             else None, loc, words) for m, url, loc, words in _BAD_URLS]
        requests += [("POST", "/api/v1/studies", json.dumps(_STUDY | {f: v}).encode(),
                      ["body", f], _NUL) for f, v in _BAD_STUDY_TEXTS.items()]
        for method, url, payload, loc, words in requests:
            conn.request(method, url, body=payload, headers=JSON | ADMIN_H)
            r = conn.getresponse()
            got, headers = r.read(), {k.lower(): v for k, v in r.getheaders()}
            _check_422(r.status, got, loc, words, url)
            assert headers.get("connection", "").lower() != "close", url
            conn.request("GET", "/api/v1/health")
            health = conn.getresponse()
            health.read()
            assert health.status == 200, url
            assert conn.sock is not None and conn.sock.getsockname() == local, url
        assert _counts(tmp_path) == before
    finally:
        conn.close()
        srv.stop()
    assert "Traceback" not in srv.log(), srv.log()[-3000:]


# ---- spreadsheets: no CSV cell is read as a formula -------------------------------------------

#: external ids a spreadsheet would run as formulas (the join link strips surrounding space)
_FORMULA_PIDS = ['=HYPERLINK("https://example.org/?leak="&A1,"click")', "+1+cmd|' /C calc'!A0",
                 "-2+3", "@SUM(1+1)", " =1+1", "=1\t+1"]
_FORMULA_NAME = ' \t=HYPERLINK("https://example.org","results")'


def test_answers_csv_has_no_formula_and_keeps_its_numbers(tmp_path):
    with client(tmp_path, admin_token=ADMIN) as c:
        study = c.post("/api/v1/studies", headers=ADMIN_H, json=_STUDY | {
            "name": _FORMULA_NAME, "max_queries": 1, "practice_queries": 1,
            "conditions": [{"selector": "random", "settings": TINY}]}).json()["id"]
        for i, pid in enumerate([*_FORMULA_PIDS, "-1.5", "plain"]):
            simulate_participant(c, study, pid, "noiseless", np.random.default_rng(i))
        r = c.get(f"/api/v1/studies/{study}/answers.csv", headers=ADMIN_H)
    assert r.status_code == 200
    header, *rows = list(csv.reader(io.StringIO(r.text)))
    col = {name: header.index(name) for name in header}
    assert len(rows) == 2 * (len(_FORMULA_PIDS) + 2)  # a practice pair and a question each
    for row in rows:
        assert row[col["study_name"]] == "'" + _FORMULA_NAME
        for cell in row:  # nothing a spreadsheet reads as a formula
            assert not cell.lstrip().startswith(("=", "+", "@")) or cell.startswith("'"), row
        assert int(row[col["step"]]) >= 0 and int(row[col["response_ms"]]) > 0
    ids = {row[col["external_id"]] for row in rows}
    assert ids == {"'" + pid.strip() for pid in _FORMULA_PIDS} | {"-1.5", "plain"}
    returns = [row[col["estimated_return_after"]] for row in rows]
    assert all(float(v) == float(v) for v in returns if v)  # numbers, negative ones too


@pytest.mark.parametrize(("cell", "written"), [
    ("=1+1", "'=1+1"), ("+1", "+1"), ("+A1", "'+A1"), ("-1.5", "-1.5"), ("-2e-05", "-2e-05"),
    ("-1-1", "'-1-1"), ("@x", "'@x"), ("\t=1", "'\t=1"), ("\r=1", "'\r=1"), ("\tx", "'\tx"),
    ("  =1", "'  =1"), ("\n-x", "'\n-x"), ("a=1", "a=1"), ("", ""), ("'=1", "'=1"),
    (-1.5, -1.5), (-3, -3), (None, None),
])
def test_safe_cell(cell, written):
    assert safe_cell(cell) == written


def test_every_csv_tpq_writes_goes_through_the_safe_writers(tmp_path):
    """The experiment's files too: a text cell that would be a formula is quoted, the numbers
    (``f"{r:.6g}"``, negative ones included) are written as they were; and no module of the
    app writes CSV any other way."""
    rows = list(csv.reader(io.StringIO(task_csv("=cmd|x", "@sel", 0, [(0, -12.5), (1, 3e-7)],
                                                {"target": 1.0, "uniform": -1.0}))))
    assert rows == [["'=cmd|x", "'@sel", "0", "0", "-12.5", "-5.75", ""],
                    ["'=cmd|x", "'@sel", "0", "1", "3e-07", "0.5", ""]]
    buf = io.StringIO()
    w = csv_dict_writer(buf, CSV_HEADER, lineterminator="\n")
    w.writeheader()
    w.writerows([dict(zip(CSV_HEADER, ["d", "-x", "1", "2", "-0.5", "+1", "0.25"], strict=True))])
    assert buf.getvalue() == ",".join(CSV_HEADER) + "\nd,'-x,1,2,-0.5,+1,0.25\n"
    spec = ExperimentSpec(domains=("mountain_car",), selectors=("random",), n_queries=1,
                          runs=1, seed=0)
    path = task_path(tmp_path, "mountain_car", "random", 0)
    path.parent.mkdir(parents=True)
    path.write_text("mountain_car,random,0,0,-1.25,0.5\n")
    assert combine(tmp_path, spec)[0]["map_return"] == "-1.25"
    # a task file without the probability column: it comes out empty
    assert (tmp_path / "curves.csv").read_text().endswith("mountain_car,random,0,0,-1.25,0.5,\n")
    root = Path(__file__).resolve().parents[2]
    raw = [str(p.relative_to(root)) for p in (root / "app").rglob("*.py")
           if p.name != "spreadsheet.py"
           and re.search(r"csv\.(writer|DictWriter)\(", p.read_text())]
    assert raw == [], raw


def test_join_limits_from_the_environment(monkeypatch, tmp_path):
    env = {"TPQ_JOIN_RATE": "3.5", "TPQ_JOIN_BURST": "7", "TPQ_STUDY_JOIN_RATE": "0",
           "TPQ_STUDY_JOIN_BURST": "9", "TPQ_JOIN_EXPIRE_S": "600"}
    for var, value in env.items():
        monkeypatch.setenv(var, value)
    s = Settings.from_env(data_dir=tmp_path)
    assert (s.join_rate, s.join_burst, s.study_join_rate, s.study_join_burst,
            s.join_expire_s) == (3.5, 7, 0.0, 9, 600)
    defaults = Settings(data_dir=tmp_path)
    assert (defaults.join_rate, defaults.join_burst, defaults.study_join_rate,
            defaults.study_join_burst, defaults.join_expire_s) == (
        DEFAULT_JOIN_RATE, DEFAULT_JOIN_BURST, DEFAULT_STUDY_JOIN_RATE,
        DEFAULT_STUDY_JOIN_BURST, DEFAULT_JOIN_EXPIRE_S)
    monkeypatch.setenv("TPQ_JOIN_EXPIRE_S", "soon")
    with pytest.raises(ValueError, match="TPQ_JOIN_EXPIRE_S must be an integer"):
        Settings.from_env(data_dir=tmp_path)
    for bad in ({"join_burst": 0}, {"study_join_burst": 0}, {"join_rate": -1.0},
                {"study_join_rate": float("inf")}, {"join_expire_s": -1}):
        with pytest.raises(ValueError):
            Settings(data_dir=tmp_path, **bad)

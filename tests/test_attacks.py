"""Attacks on the web app (issue 13, "Trust, second round"): what a hostile or careless client
sends, and what the app promises in return (``docs/security.md``).

- input: any bad body gets a 4xx that encodes (lone surrogates, bytes that are not UTF-8, deep
  nesting) and echoes long values cut short; the keep-alive connection survives it.
"""

from __future__ import annotations

import http.client
import json
from collections.abc import Iterator

import pytest

from app.api.errors import ECHO_CHARS, MESSAGE_CHARS, safe_echo, safe_message, safe_text
from tests.server_support import Server
from tests.sessions_support import client, new_session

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

#: raw bodies of POST /api/v1/sessions, each bad in a way that was a 500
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
            assert health.status == 200 and json.loads(health.read()) == {"status": "ok"}, name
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


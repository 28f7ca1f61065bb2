"""Access control, request size limit and CORS of the real app on a real SQLite file."""

from __future__ import annotations

import pytest
from sqlalchemy import create_engine, text

from app.cli import build_parser
from app.settings import DEFAULT_MAX_BODY_BYTES, DEFAULT_PORT, Settings
from tests.sessions_support import client, current_query, db_url, new_session

API = "/api/v1/sessions"
ADMIN = "admin-" + "x" * 30
ADMIN_H = {"Authorization": f"Bearer {ADMIN}"}


@pytest.fixture
def c(tmp_path):
    with client(tmp_path, admin_token=ADMIN) as c:
        yield c


def _rows(tmp_path, sid: str) -> dict[str, int]:
    e = create_engine(db_url(tmp_path))
    with e.connect() as conn:
        q = "SELECT COUNT(*) FROM queries WHERE session_id = :s"
        out = {
            "sessions": conn.execute(text("SELECT COUNT(*) FROM sessions WHERE id = :s"), {"s": sid}).scalar(),
            "queries": conn.execute(text(q), {"s": sid}).scalar(),
            "responses": conn.execute(text(
                "SELECT COUNT(*) FROM responses JOIN queries ON responses.query_id = queries.id "
                "WHERE queries.session_id = :s"), {"s": sid}).scalar(),
            "snapshots": conn.execute(text(
                "SELECT COUNT(*) FROM posterior_snapshots WHERE session_id = :s"), {"s": sid}).scalar(),
        }
    e.dispose()
    return out


# ---- listing --------------------------------------------------------------------------------


def test_listing_needs_the_admin_token(c):
    sid, h, _ = new_session(c)
    r = c.get(API)
    assert r.status_code == 401 and "bearer token" in r.json()["detail"]
    r = c.get(API, headers=h)  # a session's own token does not list
    assert r.status_code == 403 and "admin token" in r.json()["detail"]
    r = c.get(API, headers={"Authorization": f"Bearer {ADMIN}y"})
    assert r.status_code == 403


def test_admin_lists_every_session_newest_first(c):
    ids = [new_session(c, seed=s)[0] for s in (1, 2, 3)]
    r = c.get(API, headers=ADMIN_H)
    assert r.status_code == 200
    assert [s["id"] for s in r.json()] == ids[::-1]
    assert "token" not in r.json()[0]
    assert [s["id"] for s in c.get(f"{API}?limit=1&offset=1", headers=ADMIN_H).json()] == [ids[1]]
    assert c.get(f"{API}?limit=0", headers=ADMIN_H).status_code == 422


def test_without_an_admin_token_configured_nobody_lists(tmp_path):
    with client(tmp_path) as c:
        _, h, _ = new_session(c)
        for headers in (h, ADMIN_H):
            r = c.get(API, headers=headers)
            assert r.status_code == 403 and "TPQ_ADMIN_TOKEN" in r.json()["detail"]


def test_admin_token_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("TPQ_ADMIN_TOKEN", ADMIN)
    monkeypatch.setenv("TPQ_CORS_ORIGINS", "https://a.example, https://b.example")
    monkeypatch.setenv("TPQ_MAX_BODY_BYTES", "2048")
    s = Settings.from_env(data_dir=tmp_path)
    assert s.admin_token == ADMIN and s.max_body_bytes == 2048
    assert s.cors_origins == ("https://a.example", "https://b.example")
    monkeypatch.setenv("TPQ_ADMIN_TOKEN", "short")
    with pytest.raises(ValueError, match="at least 16"):
        Settings.from_env(data_dir=tmp_path)
    monkeypatch.delenv("TPQ_ADMIN_TOKEN")
    monkeypatch.setenv("TPQ_MAX_BODY_BYTES", "lots")
    with pytest.raises(ValueError, match="'lots'"):
        Settings.from_env(data_dir=tmp_path)


# ---- export and delete ----------------------------------------------------------------------


def test_admin_exports_any_session_but_cannot_answer_for_it(c):
    sid, h, _ = new_session(c)
    q = current_query(c, sid, h)
    owner = c.get(f"{API}/{sid}/export", headers=h)
    admin = c.get(f"{API}/{sid}/export", headers=ADMIN_H)
    assert admin.status_code == owner.status_code == 200
    assert admin.json()["queries"] == owner.json()["queries"]
    # the admin token reads and deletes; it does not act as the expert
    r = c.post(f"{API}/{sid}/queries/{q['id']}/answer", headers=ADMIN_H,
               json={"choice": "A", "response_ms": 1})
    assert r.status_code == 403
    assert c.get(f"{API}/{sid}/query", headers=ADMIN_H).status_code == 403
    assert c.get(f"{API}/0123456789abcdef/export", headers=ADMIN_H).status_code == 404


def test_admin_deletes_a_session_with_everything_it_holds(c, tmp_path):
    sid, h, _ = new_session(c)
    keep, hk, _ = new_session(c, seed=5)
    q = current_query(c, sid, h)
    assert c.post(f"{API}/{sid}/queries/{q['id']}/answer", headers=h,
                  json={"choice": "B", "response_ms": 3}).status_code == 200
    current_query(c, keep, hk)
    before = _rows(tmp_path, sid)
    assert before["responses"] == 1 and before["queries"] >= 1 and before["snapshots"] >= 1
    r = c.delete(f"{API}/{sid}", headers=ADMIN_H)
    assert r.status_code == 204 and r.content == b""
    assert _rows(tmp_path, sid) == {"sessions": 0, "queries": 0, "responses": 0, "snapshots": 0}
    assert c.get(f"{API}/{sid}", headers=h).status_code == 404
    assert c.delete(f"{API}/{sid}", headers=ADMIN_H).status_code == 404
    # the other session goes on
    assert _rows(tmp_path, keep)["sessions"] == 1
    assert c.get(f"{API}/{keep}/query", headers=hk).status_code == 200
    assert [s["id"] for s in c.get(API, headers=ADMIN_H).json()] == [keep]


def test_only_the_owner_or_the_admin_deletes(c, tmp_path):
    sid, h, _ = new_session(c)
    _, other, _ = new_session(c, seed=4)
    r = c.delete(f"{API}/{sid}")
    assert r.status_code == 401 and r.json()["detail"]
    r = c.delete(f"{API}/{sid}", headers=other)
    assert r.status_code == 403 and sid in r.json()["detail"]
    assert _rows(tmp_path, sid)["sessions"] == 1
    assert c.delete(f"{API}/{sid}", headers=h).status_code == 204
    assert _rows(tmp_path, sid)["sessions"] == 0


# ---- serve defaults, body size, CORS --------------------------------------------------------


def test_serve_listens_on_loopback_by_default():
    args = build_parser().parse_args(["serve"])
    assert args.host == "127.0.0.1" and args.port == DEFAULT_PORT


def _session_body(padding: int) -> bytes:
    # a valid session body padded with spaces to exactly ``padding`` bytes
    core = b'{"domain": "mountain_car", "seed": 1, "max_queries": 1, "settings": {"n_chains": 2}}'
    return core[:-1] + b" " * (padding - len(core)) + b"}"


def test_bodies_above_the_limit_are_413_and_store_nothing(c, tmp_path):
    json_h = {"Content-Type": "application/json"}
    limit = DEFAULT_MAX_BODY_BYTES
    r = c.post(API, content=_session_body(limit + 1), headers=json_h)
    assert r.status_code == 413 and str(limit) in r.json()["detail"]

    def chunks():  # no Content-Length: the limit is enforced while reading
        body = _session_body(limit + 1)
        for i in range(0, len(body), 4096):
            yield body[i:i + 4096]

    r = c.post(API, content=chunks(), headers=json_h)
    assert r.status_code == 413 and "more than" in r.json()["detail"]
    assert c.get(API, headers=ADMIN_H).json() == []
    ok = c.post(API, content=_session_body(limit), headers=json_h)  # at the limit: accepted
    assert ok.status_code == 201, ok.text
    assert len(c.get(API, headers=ADMIN_H).json()) == 1


def test_cors_is_closed_by_default(c):
    origin = {"Origin": "https://elsewhere.example"}
    r = c.get("/api/v1/health", headers=origin)
    assert r.status_code == 200
    assert not [k for k in r.headers if k.lower().startswith("access-control-")]
    pre = c.options(API, headers=origin | {"Access-Control-Request-Method": "POST"})
    assert not [k for k in pre.headers if k.lower().startswith("access-control-")]


def test_cors_opens_only_to_configured_origins(tmp_path):
    with client(tmp_path, cors_origins=("https://tpq.example",)) as c:
        r = c.get("/api/v1/health", headers={"Origin": "https://tpq.example"})
        assert r.headers["access-control-allow-origin"] == "https://tpq.example"
        pre = c.options(API, headers={"Origin": "https://tpq.example",
                                      "Access-Control-Request-Method": "POST",
                                      "Access-Control-Request-Headers": "authorization"})
        assert pre.status_code == 200 and "POST" in pre.headers["access-control-allow-methods"]
        r = c.get("/api/v1/health", headers={"Origin": "https://evil.example"})
        assert "access-control-allow-origin" not in r.headers


def test_health(c):
    r = c.get("/api/v1/health")
    assert r.status_code == 200
    assert r.json() == {"status": "ok", "learner": "embedded", "workers": 1, "detail": None}
    assert c.get("/api/v1/health?strict=true").status_code == 200


def test_health_says_when_the_learner_is_not_running(tmp_path):
    with client(tmp_path, run_worker=False) as c:
        for strict, code in ((False, 200), (True, 503)):
            r = c.get(f"/api/v1/health?strict={str(strict).lower()}")
            assert r.status_code == code
            assert r.json()["status"] == "degraded" and r.json()["workers"] == 0
            assert "no session gets its next query" in r.json()["detail"]

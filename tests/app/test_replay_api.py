"""The replay routes over HTTP against a real SQLite file: auth by header or by a signed link
(and never by a token in the URL), the cache, the held-open "next" replay, the policy replay,
the viser client and the page routes."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from urllib.parse import parse_qs, urlsplit

import pytest
from fastapi.testclient import TestClient

from app.main import create_app
from app.replay.signing import LINK_SECONDS
from app.sessions.errors import hash_token
from app.settings import Settings


@pytest.fixture(scope="module")
def client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TestClient]:
    data = tmp_path_factory.mktemp("tpq-replay-api")
    with TestClient(create_app(Settings(data_dir=data))) as c:
        c.data_dir = data  # type: ignore[attr-defined]
        yield c


def _session(client: TestClient, max_queries: int = 5) -> tuple[str, str]:
    r = client.post("/api/v1/sessions", json={"domain": "mountain_car", "selector": "random",
                                              "expert": "human", "seed": 3,
                                              "max_queries": max_queries})
    assert r.status_code == 201, r.text
    return r.json()["id"], r.json()["token"]


def _query(client: TestClient, sid: str, token: str, timeout: float = 60) -> dict:
    deadline = time.monotonic() + timeout
    while True:
        r = client.get(f"/api/v1/sessions/{sid}/query", headers={"Authorization": f"Bearer {token}"})
        if r.status_code == 200:
            return r.json()
        assert r.status_code == 202, r.text
        assert time.monotonic() < deadline, "no query was prepared"
        time.sleep(0.05)


def _auth(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


def _with(url: str, **params: str) -> str:
    """``url`` with its ``exp`` / ``sig`` replaced (the others kept)."""
    parts = urlsplit(url)
    query = {k: v[0] for k, v in parse_qs(parts.query).items()} | params
    return parts.path + "?" + "&".join(f"{k}={v}" for k, v in query.items())


def test_query_replay_by_header_or_signed_link_and_cached(client: TestClient) -> None:
    sid, token = _session(client)
    q = _query(client, sid, token)
    url = f"/api/v1/sessions/{sid}/queries/{q['id']}/replay.viser"
    by_header = client.get(url, headers=_auth(token))
    assert by_header.status_code == 200
    assert by_header.headers["content-type"] == "application/octet-stream"
    size = int.from_bytes(by_header.content[:8], "little")
    assert size > len(by_header.content) > 100  # zstd-compressed .viser
    assert q["replay_url"].startswith(url + "?exp=") and token not in q["replay_url"]
    by_link = client.get(q["replay_url"])
    assert by_link.content == by_header.content  # served from the cache, byte-identical
    cached = list((client.data_dir / "replays").rglob(f"q{q['id']}.viser"))  # type: ignore[attr-defined]
    assert len(cached) == 1 and cached[0].read_bytes() == by_header.content


def test_replay_auth_and_unknown_ids(client: TestClient) -> None:
    sid, token = _session(client)
    q = _query(client, sid, token)
    url = f"/api/v1/sessions/{sid}/queries/{q['id']}/replay.viser"
    r = client.get(url)
    assert r.status_code == 401 and "replay_url" in r.json()["detail"]
    assert client.get(url, headers=_auth("nope")).status_code == 403
    assert client.get(f"/api/v1/sessions/nosuch/queries/{q['id']}/replay.viser",
                      headers=_auth(token)).status_code == 404
    r = client.get(f"/api/v1/sessions/{sid}/queries/999999/replay.viser", headers=_auth(token))
    assert r.status_code == 404 and "999999" in r.json()["detail"]
    # a query of another session is not this session's
    sid2, token2 = _session(client)
    assert client.get(f"/api/v1/sessions/{sid2}/queries/{q['id']}/replay.viser",
                      headers=_auth(token2)).status_code == 404


def test_a_token_in_the_url_opens_no_replay(client: TestClient) -> None:
    """``?token=`` (a token in a URL reaches access logs) is refused on every replay route."""
    sid, token = _session(client)
    q = _query(client, sid, token)
    for path in (f"queries/{q['id']}/replay.viser", f"queries/{q['id']}/next/replay.viser",
                 "policy/replay.viser"):
        r = client.get(f"/api/v1/sessions/{sid}/{path}", params={"token": token, "max_wait": 0})
        assert r.status_code == 401, (path, r.status_code)
        assert "?token= is no longer accepted" in r.json()["detail"]


def test_a_signed_link_opens_its_own_replay_only(client: TestClient) -> None:
    sid, token = _session(client)
    q = _query(client, sid, token)
    link = q["replay_url"]
    assert client.get(link).status_code == 200
    sig = parse_qs(urlsplit(link).query)["sig"][0]
    exp = int(parse_qs(urlsplit(link).query)["exp"][0])
    kid = parse_qs(urlsplit(link).query)["kid"][0]
    assert 0 < exp - time.time() <= LINK_SECONDS
    bad = "0" * len(sig) if sig[0] != "0" else "1" * len(sig)
    # tampered signature, or expiry pushed later with the old signature: 403
    for tampered in (_with(link, sig=bad), _with(link, exp=str(exp + 3600)), _with(link, sig="é")):
        r = client.get(tampered)
        assert r.status_code == 403 and "signature is not valid" in r.json()["detail"], tampered
    # the signature is for this path: not another query's, not the next or the policy replay
    sid2, token2 = _session(client)
    q2 = _query(client, sid2, token2)
    others = [f"/api/v1/sessions/{sid}/queries/{q['id']}/next/replay.viser",
              f"/api/v1/sessions/{sid}/policy/replay.viser",
              f"/api/v1/sessions/{sid2}/queries/{q2['id']}/replay.viser"]
    for other in others:
        r = client.get(f"{other}?exp={exp}&kid={kid}&sig={sig}&max_wait=0")
        assert r.status_code == 403 and "signature is not valid" in r.json()["detail"], other
    # the JSON routes take no link at all
    assert client.get(f"/api/v1/sessions/{sid}/query?exp={exp}&kid={kid}&sig={sig}"
                      ).status_code == 401
    # half a link
    for half in (f"?exp={exp}", f"?sig={sig}"):
        r = client.get(urlsplit(link).path + half)
        assert r.status_code == 401 and "replay_url" in r.json()["detail"]
    # a genuine link past its expiry: 403, saying it expired and what to do
    path = urlsplit(link).path
    links = client.app.state.service.links  # type: ignore[attr-defined]
    old = links.signed_url(path, hash_token(token), now=time.time() - LINK_SECONDS - 1)
    r = client.get(old)
    assert r.status_code == 403
    assert "expired" in r.json()["detail"] and "fetch a new one" in r.json()["detail"]
    # an unknown session: 404, as with a header
    r = client.get(f"/api/v1/sessions/nosuch/queries/{q['id']}/replay.viser"
                   f"?exp={exp}&kid={kid}&sig={sig}")
    assert r.status_code == 404


def test_next_replay_is_held_until_the_answer(client: TestClient) -> None:
    sid, token = _session(client)
    q = _query(client, sid, token)
    got: dict = {}

    def fetch() -> None:
        got["r"] = client.get(q["next_replay_url"])
        got["t"] = time.monotonic()

    t = threading.Thread(target=fetch)
    t.start()
    time.sleep(0.5)
    assert "r" not in got  # still waiting: no next query before an answer
    r = client.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer",
                    headers={"Authorization": f"Bearer {token}"},
                    json={"choice": "B", "response_ms": 500})
    assert r.status_code == 200
    t.join(60)
    nxt = _query(client, sid, token)
    assert got["r"].status_code == 200 and got["r"].headers["x-query-id"] == str(nxt["id"])
    direct = client.get(nxt["replay_url"])
    assert direct.content == got["r"].content
    r = client.get(nxt["next_replay_url"] + "&max_wait=0")
    assert r.status_code == 408 and "within 0 s" in r.json()["detail"]


def test_policy_replay_and_the_viser_client_and_the_page(client: TestClient) -> None:
    sid, token = _session(client)
    _query(client, sid, token)  # the first posterior exists once the first query does
    pol = client.get(f"/api/v1/sessions/{sid}/policy", headers=_auth(token)).json()
    link = pol["replay_url"]
    assert urlsplit(link).path == f"/api/v1/sessions/{sid}/policy/replay.viser"
    assert parse_qs(urlsplit(link).query)["n"] == [str(pol["n_answers"])]
    r = client.get(link)
    assert r.status_code == 200 and len(r.content) > 100
    again = client.get(f"/api/v1/sessions/{sid}/policy/replay.viser",
                       headers={"Authorization": f"Bearer {token}"})
    assert again.content == r.content  # the same episode for the same posterior
    page = client.get("/viser-client/index.html")
    assert page.status_code == 200 and "Viser" in page.text
    for path in ("/", f"/sessions/{sid}"):
        r = client.get(path)
        assert r.status_code == 200 and "Which run is closer" in r.text


def test_out_of_range_query_ids_are_422_not_500(client: TestClient) -> None:
    sid, token = _session(client)
    for path in (f"/api/v1/sessions/{sid}/queries/{2**70}/replay.viser",
                 f"/api/v1/sessions/{sid}/queries/0/next/replay.viser"):
        r = client.get(path, headers=_auth(token))
        assert r.status_code == 422, r.text
        assert r.json()["detail"]


def test_deleting_a_session_deletes_its_cached_replays(client: TestClient) -> None:
    sid, token = _session(client)
    keep_sid, keep_token = _session(client)
    for s, t in ((sid, token), (keep_sid, keep_token)):
        q = _query(client, s, t)
        assert client.get(q["replay_url"]).status_code == 200
    replays = client.data_dir / "replays"  # type: ignore[attr-defined]
    assert list(replays.rglob(f"{sid}/*.viser")) and list(replays.rglob(f"{keep_sid}/*.viser"))
    r = client.delete(f"/api/v1/sessions/{sid}", headers={"Authorization": f"Bearer {token}"})
    assert r.status_code == 204
    assert not list(replays.rglob(f"{sid}*"))
    assert list(replays.rglob(f"{keep_sid}/*.viser"))  # another session's replays stay

"""The replays' signed links through the real app, on SQLite and on PostgreSQL: a token holder
cannot mint one, none lasts longer than links do, the server's key is shared by every instance
over the database and rotated without downtime (``tpq secrets rotate``), a participant's return
ends the links of their old token, and keys from ``TPQ_LINK_SECRET`` work the same."""

from __future__ import annotations

import contextlib
import hashlib
import hmac
import logging
import secrets
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, unquote, urlsplit

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from app import cli
from app.main import create_app
from app.replay.signing import CLOCK_SKEW_S, LINK_SECONDS, LinkKeys, sign
from app.sessions.errors import hash_token
from app.settings import Settings
from db.engine import make_engine, make_sessionmaker
from db.models import LinkKeyRow
from tests.sessions_support import DEADLINE, TINY, client, current_query, db_url, new_session, poll

ADMIN = "link-test-admin-token-0123456789"
H = {"Authorization": f"Bearer {ADMIN}"}


def _links(c: TestClient) -> LinkKeys:
    return c.app.state.service.links  # type: ignore[attr-defined]


def _kid(url: str) -> str:
    return parse_qs(urlsplit(url).query)["kid"][0]


@contextlib.contextmanager
def _instance(tmp_path: Path, name: str, **flags: Any) -> Iterator[TestClient]:
    """Another app instance (a replica) over the test's database, without a learner."""
    settings = Settings(data_dir=tmp_path / name, database_url=db_url(tmp_path),
                        run_worker=False, **flags)
    with TestClient(create_app(settings)) as c:
        yield c


def _study(c: TestClient, **body: Any) -> dict[str, Any]:
    payload = {"name": "links", "domain": "mountain_car",
               "conditions": [{"selector": "random", "settings": TINY}],
               "participants_per_condition": 5, "max_queries": 2, "practice_queries": 1,
               "check_rate": 0, "seed": 3} | body
    r = c.post("/api/v1/studies", headers=H, json=payload)
    assert r.status_code == 201, r.text
    return r.json()


def _join(c: TestClient, study_id: str, pid: str) -> tuple[str, str]:
    """Open the join link as ``pid``: the participant's id and (new) token."""
    r = c.get(f"/studies/{study_id}/join", params={"pid": pid}, follow_redirects=False)
    assert r.status_code == 303, r.text
    loc = urlsplit(r.headers["location"])
    return loc.path.rsplit("/", 1)[-1], unquote(loc.fragment.removeprefix("token="))


def _step(c: TestClient, pid: str, token: str) -> dict[str, Any]:
    h = {"Authorization": f"Bearer {token}"}
    me = c.get(f"/api/v1/participants/{pid}", headers=h).json()
    if me["stage"] == "consent":
        assert c.post(f"/api/v1/participants/{pid}/consent", headers=h,
                      json={"agree": True}).status_code == 200
    if me["stage"] in ("consent", "instructions"):
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200
    r = poll(c, f"/api/v1/participants/{pid}/step", h, lambda r: r.status_code != 202)
    assert r.status_code == 200, r.text
    return r.json()


def _forgeries(path: str, token: str, kid: str) -> list[str]:
    """Links a token holder can make: HMAC keys they can compute from their token."""
    key = hashlib.sha256(token.encode()).hexdigest()  # the stored token hash

    def mac(message: str) -> str:
        return hmac.new(key.encode(), message.encode(), hashlib.sha256).hexdigest()

    exp = 2**62
    return [f"{path}?exp={exp}&sig={mac(f'{path}|{exp}')}",  # the form without a key id
            f"{path}?exp={exp}&kid={kid}&sig={mac(f'{kid}|{path}|{exp}|{key}')}",
            f"{path}?exp={int(time.time()) + 60}&kid={kid}&sig={mac(f'{kid}|{path}|{exp}|{key}')}"]


def test_a_token_holder_cannot_mint_a_link(tmp_path: Path) -> None:
    """A token holder computes sha256(token): a link keyed by it, with ``exp=2**62`` and a
    self-made signature, would open an owner's query replay or a participant's trial replay for
    ever. The key is the server's secret, so such a link is 403."""
    with client(tmp_path, admin_token=ADMIN) as c:
        sid, h, data = new_session(c)
        q = current_query(c, sid, h)
        path = f"/api/v1/sessions/{sid}/queries/{q['id']}/replay.viser"
        for forged in _forgeries(path, data["token"], _kid(q["replay_url"])):
            r = c.get(forged)
            assert r.status_code == 403 and "signature is not valid" in r.json()["detail"], forged
        assert c.get(q["replay_url"]).status_code == 200

        study = _study(c)
        pid, token = _join(c, study["id"], "holder")
        trial = _step(c, pid, token)
        assert trial["practice"] and "/trials/" in trial["replay_url"]
        path = urlsplit(trial["replay_url"]).path
        for forged in _forgeries(path, token, _kid(trial["replay_url"])):
            r = c.get(forged)
            assert r.status_code == 403 and "signature is not valid" in r.json()["detail"], forged
        assert c.get(trial["replay_url"]).status_code == 200


def test_a_link_that_claims_to_last_longer_than_links_do_is_refused(tmp_path: Path) -> None:
    """Even signed with the server's own key: the server makes no link that lasts longer than
    :data:`LINK_SECONDS` (with :data:`CLOCK_SKEW_S` for another replica's clock)."""
    with client(tmp_path, admin_token=ADMIN) as c:
        sid, h, data = new_session(c)
        q = current_query(c, sid, h)
        path = urlsplit(q["replay_url"]).path
        holder = hash_token(data["token"])
        for seconds in (LINK_SECONDS + CLOCK_SKEW_S + 60, 10 * 365 * 86400):
            r = c.get(_links(c).signed_url(path, holder, seconds=seconds))
            assert r.status_code == 403, r.text
            assert "links last 10 minutes" in r.json()["detail"]
        assert c.get(_links(c).signed_url(path, holder)).status_code == 200


def test_links_open_on_every_instance_and_a_rotation_needs_no_restart(
        tmp_path: Path, capsys: pytest.CaptureFixture[str],
        caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.DEBUG)
    url = db_url(tmp_path)
    engine = make_engine(url)
    maker = make_sessionmaker(engine)
    with client(tmp_path, admin_token=ADMIN) as a, _instance(tmp_path, "b") as b:
        sid, h, _ = new_session(a)
        first = current_query(a, sid, h)["replay_url"]
        kid1 = _kid(first)
        assert a.get(first).status_code == 200 and b.get(first).status_code == 200
        assert _links(b).signing_kid == kid1  # one key in the database, made once

        # an operator rotates from the command line while both instances serve
        assert cli.main(["secrets", "rotate", "--db", url]) == 0
        out = capsys.readouterr().out
        # a's periodic re-read (every REFRESH_S in a server; made short here) takes it up
        _links(a).stop()
        _links(a).start(every=0.02)
        deadline = time.monotonic() + DEADLINE
        while _links(a).signing_kid == kid1:
            assert time.monotonic() < deadline, "the instance never read the new key"
            time.sleep(0.02)
        second = current_query(a, sid, h)["replay_url"]
        kid2 = _kid(second)
        assert kid2 != kid1 and f"key {kid2} signs" in out
        # b has not read key 2 yet: a link naming it makes b read the keys again
        assert _links(b).signing_kid == kid1
        assert b.get(second).status_code == 200 and _links(b).signing_kid == kid2
        for c in (a, b):  # the old key's links open until they expire
            assert c.get(first).status_code == 200

        # twenty minutes on (the rotation moved back in the database): key 1 verifies nothing,
        # not even a fresh link made by someone who holds its secret
        with maker() as db:
            old_secret = db.scalar(select(LinkKeyRow.secret).where(LinkKeyRow.id == int(kid1)))
            db.execute(update(LinkKeyRow).where(LinkKeyRow.id == int(kid2)).values(
                created_at=datetime.now(UTC) - timedelta(minutes=20)))
            db.commit()
        path = urlsplit(first).path
        exp = int(time.time()) + LINK_SECONDS
        holder = hash_token(h["Authorization"].removeprefix("Bearer "))
        leaked = (f"{path}?exp={exp}&kid={kid1}"
                  f"&sig={sign(old_secret, kid1, path, exp, holder)}")
        for c in (a, b):
            _links(c).reload()  # what their re-read does within REFRESH_S
            for link in (first, leaked):
                r = c.get(link)
                assert r.status_code == 403 and "retired by a rotation" in r.json()["detail"]
            assert c.get(second).status_code == 200

        # --revoke: every link made so far stops opening, at once
        assert cli.main(["secrets", "rotate", "--revoke", "--db", url]) == 0
        for c in (a, b):
            _links(c).reload()
            r = c.get(second)
            assert r.status_code == 403 and "does not hold" in r.json()["detail"]
        third = current_query(a, sid, h)["replay_url"]
        assert _kid(third) not in (kid1, kid2) and b.get(third).status_code == 200

        # the keys are listed by id, never by their secrets, and no response holds a secret
        capsys.readouterr()
        assert cli.main(["secrets", "list", "--db", url]) == 0
        listed = capsys.readouterr().out
        assert f"key {_kid(third)}" in listed and "signs" in listed
        with maker() as db:
            stored = [bytes(s) for s in db.scalars(select(LinkKeyRow.secret))]
            db.commit()
        shown = listed + a.get(f"/api/v1/sessions/{sid}/export?posterior=true",
                               headers=h).text + a.get("/api/v1/health").text
        for s in stored + [old_secret]:
            assert s.hex() not in shown and s.hex() not in caplog.text
            assert repr(s) not in caplog.text
    engine.dispose()


def test_a_participants_return_ends_the_links_of_the_old_token(tmp_path: Path) -> None:
    """A return through the join link stores a new token hash for the participant; every link
    made for the old token (a trial's replay and a question's) stops opening."""
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c)
        pid, token = _join(c, study["id"], "back-again")
        trial = _step(c, pid, token)
        assert c.post(f"/api/v1/participants/{pid}/answer",
                      headers={"Authorization": f"Bearer {token}"},
                      json={"step": trial["step"], "choice": "A", "response_ms": 9}
                      ).status_code == 200
        question = _step(c, pid, token)
        assert not question["practice"] and "/queries/" in question["replay_url"]
        old = [trial["replay_url"], question["replay_url"]]
        for link in old:
            assert c.get(link).status_code == 200

        again, new_token = _join(c, study["id"], "back-again")  # the same browser, again
        assert again == pid and new_token != token
        for link in old:
            r = c.get(link)
            assert r.status_code == 403 and "signature is not valid" in r.json()["detail"], link
        fresh = _step(c, pid, new_token)
        assert fresh["step"] == question["step"] and c.get(fresh["replay_url"]).status_code == 200
        # the participant's session's query links are the participant's, not the session's
        assert _kid(fresh["replay_url"]) == _links(c).signing_kid


def test_secrets_from_the_environment_sign_on_every_instance_and_rotate(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """``TPQ_LINK_SECRET``: the first secret signs, every listed one verifies; rotated by listing
    the new one second, then first, then alone; the database then holds no key."""
    new, old = secrets.token_hex(32), secrets.token_hex(32)

    def instance(value: str, name: str, **flags: Any) -> TestClient:
        monkeypatch.setenv("TPQ_LINK_SECRET", value)
        settings = Settings.from_env(data_dir=tmp_path / name, database_url=db_url(tmp_path),
                                     admin_token=ADMIN, **flags)
        return TestClient(create_app(settings))

    with instance(old, "a") as a:
        sid, h, _ = new_session(a)
        before = current_query(a, sid, h)["replay_url"]
        assert _kid(before).startswith("e") and a.get(before).status_code == 200
        with instance(f"{old},{new}", "b", run_worker=False) as b:  # step 1: accepted
            assert b.get(before).status_code == 200
            assert _kid(current_query(b, sid, h)["replay_url"]) == _kid(before)
    with instance(f"{new},{old}", "c", run_worker=False) as c:  # step 2: signs
        after = current_query(c, sid, h)["replay_url"]
        assert _kid(after) != _kid(before)
        assert c.get(before).status_code == 200 and c.get(after).status_code == 200
    with instance(new, "d", run_worker=False) as d:  # step 3, once the old links expired
        r = d.get(before)
        assert r.status_code == 403 and "does not hold" in r.json()["detail"]
        assert d.get(after).status_code == 200
    engine = make_engine(db_url(tmp_path))
    with make_sessionmaker(engine)() as db:
        assert db.scalars(select(LinkKeyRow)).all() == []
    engine.dispose()

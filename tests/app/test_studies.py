"""Studies through the real app (lifespan, learner, database), on SQLite and on PostgreSQL:
the researcher's API, balanced assignment, resuming by external id, practice pairs and checks
kept out of the likelihood, the CSV, exclusion by check pass rate, pause/close, and that no
participant can see the condition or another participant's data."""

from __future__ import annotations

import csv
import io
import threading
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from datetime import timedelta
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import create_engine, text
from sqlalchemy.orm import Session

from app.studies.results import CSV_COLUMNS
from app.studies.simulate import simulate_participant
from db.models import ParticipantRow
from tests.sessions_support import (
    TINY,
    answer,
    client,
    current_query,
    db_url,
    new_session,
    poll,
    replay_export,
)

ADMIN = "study-test-admin-token-0123456789"
H = {"Authorization": f"Bearer {ADMIN}"}


def _study(c: TestClient, **body: Any) -> dict[str, Any]:
    payload = {"name": "pilot", "domain": "mountain_car",
               "conditions": [{"selector": s, "settings": TINY} for s in ("random", "qbd", "ebc")],
               "participants_per_condition": 10, "max_queries": 3, "seed": 7} | body
    r = c.post("/api/v1/studies", headers=H, json=payload)
    assert r.status_code == 201, r.text
    return r.json()


def _join(c: TestClient, study_id: str, **params: str) -> tuple[str, dict[str, str]]:
    r = c.get(f"/studies/{study_id}/join", params=params, follow_redirects=False)
    assert r.status_code == 303, r.text
    loc = urlsplit(r.headers["location"])
    assert loc.path.startswith("/participate/") and r.headers["cache-control"] == "no-store"
    return loc.path.rsplit("/", 1)[-1], {
        "Authorization": f"Bearer {unquote(loc.fragment.removeprefix('token='))}"}


def _through_intro(c: TestClient, pid: str, h: dict[str, str]) -> None:
    me = c.get(f"/api/v1/participants/{pid}", headers=h).json()
    if me["stage"] == "consent":
        assert c.post(f"/api/v1/participants/{pid}/consent", headers=h,
                      json={"agree": True}).status_code == 200
    assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200


def _step(c: TestClient, pid: str, h: dict[str, str]) -> dict[str, Any]:
    r = poll(c, f"/api/v1/participants/{pid}/step", h, lambda r: r.status_code != 202)
    assert r.status_code == 200, r.text
    return r.json()


def test_creating_a_study_needs_the_admin_and_valid_settings(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        good = {"name": "s", "domain": "cart_pole", "conditions": [{"selector": "qbd"}],
                "participants_per_condition": 2, "max_queries": 5}
        assert c.post("/api/v1/studies", json=good).status_code == 401
        assert c.post("/api/v1/studies", json=good,
                      headers={"Authorization": "Bearer not-the-admin"}).status_code == 403
        for change, named in (({"domain": "pong"}, "pong"),
                              ({"conditions": [{"selector": "best"}]}, "best"),
                              ({"conditions": [{"selector": "qbd", "settings": {"n_chains": 0}}]},
                               "n_chains"),
                              ({"conditions": []}, "conditions"),
                              ({"check_rate": 1.5}, "check_rate"),
                              ({"completion_url": "javascript:alert(1)"}, "completion_url"),
                              ({"participants_per_condition": 0}, "participants_per_condition")):
            r = c.post("/api/v1/studies", headers=H, json=good | change)
            assert r.status_code == 422 and named in r.text, (change, r.text)
        assert c.get("/api/v1/studies", headers=H).json() == []
        assert c.get("/api/v1/studies/nope", headers=H).status_code == 404


def test_thirty_participants_are_balanced_and_a_returning_id_resumes(tmp_path: Path) -> None:
    # one test client is one address: no limit of joins per address here
    with client(tmp_path, admin_token=ADMIN, run_worker=False, join_rate=0) as c:
        study = _study(c)
        browsers = [TestClient(c.app) for _ in range(30)]  # each person's own cookies
        joined = [_join(b, study["id"], PROLIFIC_PID=f"p{i}", STUDY_ID="x")
                  for i, b in enumerate(browsers)]
        view = c.get(f"/api/v1/studies/{study['id']}", headers=H).json()
        assert [k["enrolled"] for k in view["conditions"]] == [10, 10, 10]
        assert view["enrolled"] == 30
        # the assignment is the study seed's: a second study of the same seed assigns the same
        again = _study(c)
        for i in range(30):
            _join(c, again["id"], pid=f"p{i}")
        results = [c.get(f"/api/v1/studies/{s['id']}/results", headers=H).json()
                   for s in (study, again)]
        order = [[p["condition"] for p in r["participants"]] for r in results]
        assert order[0] == order[1]
        assert all(sorted(Counter(order[0][k:k + 3]).values()) == [1, 1, 1]
                   for k in range(0, 30, 3))  # balanced after every third enrolment
        assert results[0]["participants"][4]["external_id"] == "p4"
        # the same person again: their own participant, a new key, the old one revoked
        pid, old = joined[4]
        pid2, new = _join(browsers[4], study["id"], PROLIFIC_PID="p4")
        assert pid2 == pid
        assert c.get(f"/api/v1/participants/{pid}", headers=old).status_code == 403
        assert c.get(f"/api/v1/participants/{pid}", headers=new).status_code == 200
        assert c.get(f"/api/v1/studies/{study['id']}", headers=H).json()["enrolled"] == 30
        # full: a new person is told so, a known one still resumes
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "p30"}, follow_redirects=False)
        assert r.status_code == 409 and "all the participants it needs" in r.text
        assert _join(browsers[7], study["id"], pid="p7")[0] == joined[7][0]
        assert c.get("/studies/nope/join", follow_redirects=False).status_code == 404


def test_checks_and_practice_never_reach_the_likelihood(tmp_path: Path) -> None:
    """A simulated participant answers practice pairs, checks and queries over the API; the
    stored posteriors and queries are recomputed bit for bit from the learning answers alone."""
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "qbd", "settings": TINY}], max_queries=4,
                       practice_queries=2, check_rate=0.5, consent="I agree to **take part**.")
        done = simulate_participant(c, study["id"], "sim-1", "noiseless", np.random.default_rng(3))
        assert done.steps == 2 + 2 + 4 and done.completion_code
        results = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        (p,) = results["participants"]
        assert (p["answers"], p["practice_answered"], p["checks_answered"]) == (4, 2, 2)
        assert p["stage"] == "complete" and p["check_pass_rate"] is not None
        sid = p["session_id"]
        poll(c, f"/api/v1/sessions/{sid}/export", H,
             lambda r: r.json()["session"]["status"] == "finished"
             and len(r.json()["snapshots"]) == 5)
        export = c.get(f"/api/v1/sessions/{sid}/export?posterior=true", headers=H).json()
        assert [q["answer"] is not None for q in export["queries"]] == [True] * 4
        replay_export(export)  # every posterior from the 4 learning answers alone
        everything = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        trials = everything["participants"][0]["trials"]
        assert [t["kind"] for t in trials] == ["practice", "practice", "target_vs_uniform",
                                               "identical"]
        assert all(t["choice"] is not None for t in trials)
        assert trials[3]["choice"] == "equal" and trials[3]["expected"] == "equal"


def test_answers_csv_pass_rates_and_exclusion(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "random", "settings": TINY}], max_queries=3,
                       practice_queries=1, check_rate=0.67)
        sid = study["id"]
        simulate_participant(c, sid, "good", "noiseless", np.random.default_rng(0))
        pid, h = _join(c, sid, pid="careless")  # answers A to everything
        _through_intro(c, pid, h)
        while True:
            step = _step(c, pid, h)
            r = c.post(f"/api/v1/participants/{pid}/answer", headers=h,
                       json={"step": step["step"], "choice": "A", "response_ms": 900})
            assert r.status_code == 200, r.text
            if r.json()["stage"] == "complete":
                break
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{sid}/answers.csv", headers=H).text)))
        assert tuple(rows[0]) == CSV_COLUMNS
        careless = [r for r in rows if r["external_id"] == "careless"]
        assert [r["step"] for r in careless] == [str(i) for i in range(1 + 2 + 3)]
        assert [(r["practice"], r["check"]) for r in careless].count(("0", "1")) == 2
        assert [r["query_index"] for r in careless if r["check"] == "0" and r["practice"] == "0"] \
            == ["0", "1", "2"]
        checks = [r for r in careless if r["check"] == "1"]
        assert {r["check_kind"] for r in checks} == {"target_vs_uniform", "identical"}
        assert [r["passed"] for r in checks if r["check_kind"] == "identical"] == ["0"]
        assert all(r["answered_at"].endswith("+00:00") and r["choice"] == "A" for r in careless)
        res = c.get(f"/api/v1/studies/{sid}/results", headers=H).json()
        rate = {p["external_id"]: p["check_pass_rate"] for p in res["participants"]}
        assert rate["good"] == 1.0 and rate["careless"] <= 0.5
        assert c.patch(f"/api/v1/studies/{sid}", headers=H,
                       json={"min_check_pass": 0.75}).status_code == 200
        res = c.get(f"/api/v1/studies/{sid}/results", headers=H).json()
        assert {p["external_id"]: p["excluded"] for p in res["participants"]} == {
            "good": False, "careless": True}
        assert res["conditions"][0]["participants"] == 1
        rows_after = c.get(f"/api/v1/studies/{sid}/answers.csv", headers=H).text
        assert len(list(csv.DictReader(io.StringIO(rows_after)))) == len(rows)  # nothing deleted


def test_paused_and_closed_studies_take_nobody_new(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c)
        sid = study["id"]
        pid, h = _join(c, sid, pid="early")
        for status, joins in (("paused", False), ("open", True), ("closed", False)):
            r = c.patch(f"/api/v1/studies/{sid}", headers=H, json={"status": status})
            assert r.status_code == 200 and r.json()["status"] == status
            r = TestClient(c.app).get(f"/studies/{sid}/join", params={"pid": f"new-{status}"},
                                      follow_redirects=False)  # another person's browser
            assert (r.status_code == 303) == joins, r.text
            if not joins:
                assert r.status_code == 409 and status in r.text
        assert c.patch(f"/api/v1/studies/{sid}", headers=H,
                       json={"status": "open"}).status_code == 409
        assert c.get(f"/api/v1/studies/{sid}", headers=H).json()["closed_at"] is not None
        # an enrolled participant of a closed study goes on
        assert c.get(f"/api/v1/participants/{pid}", headers=h).status_code == 200
        assert _join(c, sid, pid="early")[0] == pid


def test_a_participant_sees_neither_the_condition_nor_anyone_else(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, practice_queries=1, consent="Agree? <script>alert(1)</script> "
                       "[x](javascript:alert(1))")
        a, ha = _join(c, study["id"], pid="a")
        b, hb = _join(c, study["id"], pid="b")
        me = c.get(f"/api/v1/participants/{a}", headers=ha).json()
        assert "<script>" not in me["consent_html"] and "&lt;script&gt;" in me["consent_html"]
        assert "href" not in me["consent_html"]
        assert me["stage"] == "consent"
        shown = str(me) + str(c.get(f"/api/v1/participants/{a}/step", headers=ha).json())
        for word in ("random", "qbd", "ebc", "selector", "condition", "check"):
            assert word not in shown.lower(), word
        assert c.get(f"/api/v1/participants/{b}", headers=ha).status_code == 403
        assert c.get(f"/api/v1/participants/{b}").status_code == 401
        assert c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                      json={"step": 0, "choice": "A", "response_ms": 1}).status_code == 409
        _through_intro(c, a, ha)
        step = _step(c, a, ha)
        assert step["practice"] and step["step"] == 0 and "thetas" not in step
        assert c.get(step["replay_url"]).status_code == 200
        other = step["replay_url"].replace(a, b)
        assert c.get(other).status_code == 403  # a's link opens a's trial only
        assert c.get(step["replay_url"].split("?")[0]).status_code == 422  # no signature
        # steps answer in order; the same answer again is the same body, another is refused
        assert c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                      json={"step": 1, "choice": "A", "response_ms": 1}).status_code == 409
        first = c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                       json={"step": 0, "choice": "B", "response_ms": 5})
        assert first.status_code == 200
        assert c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                      json={"step": 0, "choice": "B", "response_ms": 5}).json() == first.json()
        assert c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                      json={"step": 0, "choice": "A", "response_ms": 5}).status_code == 409
        assert c.post(f"/api/v1/participants/{a}/answer", headers=ha,
                      json={"step": 99, "choice": "A", "response_ms": 5}).status_code == 404
        # a participant's key opens nothing of the researcher's or of the session API
        assert c.get(f"/api/v1/studies/{study['id']}", headers=ha).status_code == 403
        assert c.get("/api/v1/sessions", headers=ha).status_code == 403


def test_declining_the_consent_ends_the_participation(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, consent="Do you agree?")
        pid, h = _join(c, study["id"], pid="no")
        r = c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": False})
        assert r.json()["stage"] == "declined"
        assert c.post(f"/api/v1/participants/{pid}/consent", headers=h,
                      json={"agree": True}).status_code == 409
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 409
        assert c.get(f"/api/v1/participants/{pid}/step", headers=h).status_code == 409
        view = c.get(f"/api/v1/studies/{study['id']}", headers=H).json()
        assert view["enrolled"] == 0  # a declined person takes no place in a condition


@pytest.mark.parametrize("panel", ["pid", "PROLIFIC_PID", "workerId", "participantId"])
def test_panel_parameters_name_the_participant(tmp_path: Path, panel: str) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c)
        pid, _ = _join(c, study["id"], **{panel: "ext-1", "SESSION_ID": "s9"})
        assert _join(c, study["id"], **{panel: "ext-1"})[0] == pid
        export = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        (p,) = export["participants"]
        assert p["external_id"] == "ext-1" and p["panel"] == {"SESSION_ID": "s9"}


def test_the_join_link_keeps_the_servers_cap_of_active_sessions(tmp_path: Path) -> None:
    """Participants who have begun hold sessions: at the server's cap a new one is told to
    come back (a join makes no session itself; the cap is met at the join and at the begin)."""
    with client(tmp_path, admin_token=ADMIN, run_worker=False, max_active_sessions=2,
                session_rate=1, session_burst=1) as c:
        study = _study(c)
        browsers = [TestClient(c.app) for _ in range(3)]
        first = [_join(b, study["id"], pid=f"p{i}") for i, b in enumerate(browsers)]
        for pid, h in first[:2]:
            _through_intro(c, pid, h)  # beyond the session API's per-address burst
        late, hl = first[2]
        assert c.post(f"/api/v1/participants/{late}/consent", headers=hl,
                      json={"agree": True}).status_code == 200
        r = c.post(f"/api/v1/participants/{late}/begin", headers=hl)
        assert r.status_code == 429 and r.headers["retry-after"] and "TPQ_MAX_ACTIVE" in r.text
        assert c.get(f"/api/v1/participants/{late}", headers=hl).json()["stage"] == "instructions"
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "p3"}, follow_redirects=False)
        assert r.status_code == 429 and r.headers["retry-after"] and "try again" in r.text
        assert _join(browsers[0], study["id"], pid="p0")[0] == first[0][0]  # known: resumes
        assert c.get(f"/api/v1/studies/{study['id']}", headers=H).json()["enrolled"] == 3


@pytest.mark.slow
def test_the_branch_of_an_answer_is_the_query_that_answer_stores(tmp_path: Path) -> None:
    """The next query prepared for "A" and for "B" (shown at the key press by the pages) is
    the query the answer then stores, by digest, through the session API and a participant's."""
    with client(tmp_path, admin_token=ADMIN) as c:
        sid, h, _ = new_session(c, max_queries=4)
        for choice in ("A", "B", "A"):
            q = current_query(c, sid, h)
            r = c.get(f"/api/v1/sessions/{sid}/queries/{q['id']}/branches?wait=30", headers=h)
            branches = r.json()
            assert set(branches) == {"A", "B"} and all(branches.values()), branches
            replay = c.get(branches[choice]["replay_url"])
            assert replay.status_code == 200 and replay.content
            assert c.get(branches[choice]["replay_url"].replace("/A/", "/B/")
                         .replace("/B/", "/A/" if choice == "B" else "/B/")).status_code == 403
            assert answer(c, sid, h, q["id"], choice).status_code == 200
            assert current_query(c, sid, h)["digest"] == branches[choice]["digest"]
            # a hidden client may fetch its recording only after the answer: both still open
            for link in branches.values():
                assert c.get(link["replay_url"]).status_code == 200
        last = current_query(c, sid, h)  # the last query has no next one
        assert c.get(f"/api/v1/sessions/{sid}/queries/{last['id']}/branches",
                     headers=h).json() == {"A": None, "B": None}
        # a participant's: where the next step is a question
        study = _study(c, conditions=[{"selector": "qbd", "settings": TINY}], max_queries=3)
        pid, ph = _join(c, study["id"], pid="b")
        _through_intro(c, pid, ph)
        step = _step(c, pid, ph)
        assert not step["next_known"]
        got = c.get(f"/api/v1/participants/{pid}/branches?step=0&wait=30", headers=ph).json()
        assert all(got.values()), got
        c.post(f"/api/v1/participants/{pid}/answer", headers=ph,
               json={"step": 0, "choice": "B", "response_ms": 10})
        assert _step(c, pid, ph)["digest"] == got["B"]["digest"]
        assert c.get(f"/api/v1/participants/{pid}/branches?step=2", headers=ph).json() == {
            "A": None, "B": None}  # the last step


# ---- the join link: who comes back, how many at once, all or nothing -----------------------
def _count(tmp_path: Path, table: str, where: str = "") -> int:
    """Rows of ``table`` in the test's database, read past the app."""
    engine = create_engine(db_url(tmp_path))
    try:
        with engine.connect() as conn:
            return int(conn.execute(text(f"SELECT COUNT(*) FROM {table} {where}")).scalar())
    finally:
        engine.dispose()


def _sql(tmp_path: Path, *statements: str) -> None:
    engine = create_engine(db_url(tmp_path))
    try:
        with engine.begin() as conn:
            for statement in statements:
                conn.execute(text(statement))
    finally:
        engine.dispose()


def _age(tmp_path: Path, participant_id: str, hours: float) -> None:
    """Move a participant's join ``hours`` into the past (the expiry reads the stored time)."""
    engine = create_engine(db_url(tmp_path))
    try:
        with Session(engine) as db:
            row = db.get(ParticipantRow, participant_id)
            assert row is not None
            row.created_at = row.created_at - timedelta(hours=hours)
            db.commit()
    finally:
        engine.dispose()


def _complete(c: TestClient, pid: str, h: dict[str, str]) -> None:
    _through_intro(c, pid, h)
    while True:
        step = _step(c, pid, h)
        r = c.post(f"/api/v1/participants/{pid}/answer", headers=h,
                   json={"step": step["step"], "choice": "A", "response_ms": 500})
        assert r.status_code == 200, r.text
        if r.json()["stage"] == "complete":
            return


def test_a_known_pid_from_another_browser_is_refused_and_changes_nothing(tmp_path: Path) -> None:
    """Panel ids are not secrets: a second join with one resumes only from the browser that
    joined (its cookie) or with the panel's session id of that join."""
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "random", "settings": TINY}], max_queries=1)
        first = TestClient(c.app)
        pid, h = _join(first, study["id"], PROLIFIC_PID="p1", SESSION_ID="s-first", STUDY_ID="x")
        _complete(c, pid, h)
        code = c.get(f"/api/v1/participants/{pid}", headers=h).json()["completion_code"]
        assert code
        for params in ({"PROLIFIC_PID": "p1"}, {"PROLIFIC_PID": "p1", "SESSION_ID": "s-other"},
                       {"pid": " p1 ", "SESSION_ID": ""}):
            stranger = TestClient(c.app)
            r = stranger.get(f"/studies/{study['id']}/join", params=params,
                             follow_redirects=False)
            assert r.status_code == 409, r.text
            assert "another browser" in r.text and "contact the researcher" in r.text
            assert code not in r.text and pid not in r.text and "location" not in r.headers
            assert "tpq_resume" not in r.headers.get("set-cookie", "")
            stranger.cookies.set("tpq_resume", "guessed")
            assert stranger.get(f"/studies/{study['id']}/join", params=params,
                                follow_redirects=False).status_code == 409
        # nothing changed: the first holder's key still works, still one participant
        me = c.get(f"/api/v1/participants/{pid}", headers=h)
        assert me.status_code == 200 and me.json()["completion_code"] == code
        assert _count(tmp_path, "participants") == 1
        # the same browser comes back: its own participant, a new key, the old one revoked
        again, h2 = _join(first, study["id"], PROLIFIC_PID="p1")
        assert again == pid
        assert c.get(f"/api/v1/participants/{pid}", headers=h).status_code == 403
        assert c.get(f"/api/v1/participants/{pid}", headers=h2).json()["completion_code"] == code


def test_the_panels_session_id_resumes_in_another_browser(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c)
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "c"}, follow_redirects=False)
        cookie = r.headers["set-cookie"]  # the resume secret: this browser, this link only
        assert f"Path=/studies/{study['id']}/join" in cookie and "HttpOnly" in cookie
        assert "SameSite=lax" in cookie and "Secure" not in cookie  # plain http here
        (p,) = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()["participants"]
        assert c.cookies.get("tpq_resume") not in str(p)  # only its sha256 is stored
        pid, h = _join(TestClient(c.app), study["id"], PROLIFIC_PID="p1", SESSION_ID="s-1")
        phone = TestClient(c.app)  # another device, from the panel's link
        again, h2 = _join(phone, study["id"], PROLIFIC_PID="p1", SESSION_ID="s-1")
        assert again == pid and phone.cookies.get("tpq_resume")
        assert c.get(f"/api/v1/participants/{pid}", headers=h).status_code == 403
        assert c.get(f"/api/v1/participants/{pid}", headers=h2).status_code == 200
        assert _join(phone, study["id"], PROLIFIC_PID="p1")[0] == pid  # now by its cookie
        # MTurk's preview id names nobody: it enrols and resumes nobody (the preview page)
        _join(TestClient(c.app), study["id"], workerId="w1", assignmentId="A-1")
        r = TestClient(c.app).get(f"/studies/{study['id']}/join", params={
            "workerId": "w1", "assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE"},
            follow_redirects=False)
        assert r.status_code == 200 and "preview" in r.text
        r = TestClient(c.app).get(f"/studies/{study['id']}/join", params={
            "workerId": "w1", "assignmentId": "A-2"}, follow_redirects=False)
        assert r.status_code == 409  # another assignment, another browser: not them


def test_concurrent_joins_with_one_pid_make_one_participant(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c)
        browsers = [TestClient(c.app) for _ in range(20)]
        barrier = threading.Barrier(len(browsers))

        def join(b: TestClient) -> int:
            barrier.wait()
            return b.get(f"/studies/{study['id']}/join", params={"pid": "same"},
                         follow_redirects=False).status_code

        with ThreadPoolExecutor(len(browsers)) as pool:
            codes = list(pool.map(join, browsers))
        assert sorted(codes) == [303] + [409] * 19, codes
        assert _count(tmp_path, "participants") == 1
        winner = browsers[codes.index(303)]
        assert _join(winner, study["id"], pid="same")  # the one that joined resumes


def test_a_flood_of_joins_from_one_address_is_cut_and_others_still_create_sessions(
        tmp_path: Path) -> None:
    """The attack: joins from one address enough to fill the server's cap of active sessions
    (1,100 against 1,000), so that nobody could create a session."""
    with client(tmp_path, admin_token=ADMIN, run_worker=False, max_active_sessions=5,
                join_rate=0.01, join_burst=10) as c:  # a token every 100 minutes
        study = _study(c, participants_per_condition=1000)
        codes, retry = [], set()
        for i in range(200):
            r = c.get(f"/studies/{study['id']}/join", params={"pid": f"f{i}"},
                      follow_redirects=False)
            codes.append(r.status_code)
            if r.status_code == 429:
                retry.add(int(r.headers["retry-after"]))
                assert "TPQ_JOIN_RATE" in r.text and "<h1>Too many visits</h1>" in r.text
        assert codes == [303] * 10 + [429] * 190
        assert min(retry) > 0
        assert _count(tmp_path, "participants") == 10
        assert _count(tmp_path, "sessions") == 0  # a join makes no session
        other = TestClient(c.app, client=("192.0.2.8", 50000))
        r = other.post("/api/v1/sessions", json={"domain": "mountain_car", "selector": "random",
                                                 "max_queries": 1, "settings": TINY})
        assert r.status_code == 201, r.text
        assert other.get(f"/studies/{study['id']}/join", params={"pid": "o"},
                         follow_redirects=False).status_code == 303  # its own bucket


def test_a_study_takes_new_participants_at_its_own_rate(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False, join_rate=0,
                study_join_rate=0.01, study_join_burst=3) as c:
        study, other = _study(c), _study(c)
        browsers = [TestClient(c.app, client=(f"192.0.2.{i}", 4000)) for i in range(5)]
        codes = [b.get(f"/studies/{study['id']}/join", params={"pid": f"a{i}"},
                       follow_redirects=False) for i, b in enumerate(browsers)]
        assert [r.status_code for r in codes] == [303, 303, 303, 429, 429]
        assert int(codes[3].headers["retry-after"]) > 0 and "TPQ_STUDY_JOIN_RATE" in codes[3].text
        assert _join(browsers[0], study["id"], pid="a0")  # coming back takes no new place
        assert _join(browsers[4], other["id"], pid="a4")  # another study has its own
        assert c.get(f"/api/v1/studies/{study['id']}", headers=H).json()["enrolled"] == 3


def test_a_studys_cap_of_active_participants(tmp_path: Path) -> None:
    """Beyond ``max_active_participants`` participants in the tasks, newcomers are asked to
    come back (at the join and at the begin); a place opens when one finishes."""
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "random", "settings": TINY}], max_queries=1,
                       max_active_participants=1)
        assert study["max_active_participants"] == 1 and study["active"] == 0
        a, ha = _join(TestClient(c.app), study["id"], pid="a")
        b, hb = _join(TestClient(c.app), study["id"], pid="b")  # nobody has begun yet
        _through_intro(c, a, ha)
        r = c.post(f"/api/v1/participants/{b}/begin", headers=hb)
        assert r.status_code == 429 and int(r.headers["retry-after"]) > 0, r.text
        assert "as many as it takes at once" in r.json()["detail"]
        assert c.get(f"/api/v1/participants/{b}", headers=hb).json()["stage"] == "instructions"
        r = TestClient(c.app).get(f"/studies/{study['id']}/join", params={"pid": "c"},
                                  follow_redirects=False)
        assert r.status_code == 429 and int(r.headers["retry-after"]) > 0
        assert "The study is busy" in r.text
        view = c.get(f"/api/v1/studies/{study['id']}", headers=H).json()
        assert (view["active"], view["enrolled"]) == (1, 2)
        _complete(c, a, ha)
        assert c.post(f"/api/v1/participants/{b}/begin", headers=hb).status_code == 200
        assert c.patch(f"/api/v1/studies/{study['id']}", headers=H,
                       json={"max_active_participants": 2}).json()["max_active_participants"] == 2
        assert _join(TestClient(c.app), study["id"], pid="c")


def test_a_join_writes_no_session_and_no_trials_until_the_participant_begins(
        tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, practice_queries=2, check_rate=0.5, max_queries=4, consent="Agree?")
        pid, h = _join(c, study["id"], pid="lazy")
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (0, 0)
        me = c.get(f"/api/v1/participants/{pid}", headers=h).json()
        assert (me["stage"], me["total_steps"], me["answered_steps"]) == ("consent", 8, 0)
        assert c.post(f"/api/v1/participants/{pid}/consent", headers=h,
                      json={"agree": True}).status_code == 200
        assert c.get(f"/api/v1/participants/{pid}/step", headers=h).status_code == 409
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (0, 0)
        export = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        assert export["participants"][0]["session"] is None
        summary = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        assert summary["participants"][0]["session_id"] is None
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).json()["stage"] == "practice"
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (1, 2)  # 2 steps
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (1, 2)  # once
        step = _step(c, pid, h)
        assert step["practice"] and step["next_known"]
        assert c.get(step["next_replay_url"]).status_code == 200  # made: the page loads it
        assert _count(tmp_path, "trials") == 2
        assert c.post(f"/api/v1/participants/{pid}/answer", headers=h, json={
            "step": 0, "choice": "A", "response_ms": 9}).status_code == 200
        assert _count(tmp_path, "trials") == 2  # step 2 is a question: nothing to make
        assert _step(c, pid, h)["step"] == 1


def test_participants_who_never_begin_expire_and_free_their_place(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, conditions=[{"selector": "random", "settings": TINY}],
                       participants_per_condition=1, consent="Agree?")
        slow = TestClient(c.app)
        a, ha = _join(slow, study["id"], pid="slow")
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "next"}, follow_redirects=False)
        assert r.status_code == 409 and "all the participants it needs" in r.text
        _age(tmp_path, a, hours=3)  # TPQ_JOIN_EXPIRE_S: 2 h by default
        assert c.get(f"/api/v1/participants/{a}", headers=ha).json()["stage"] == "expired"
        view = c.get(f"/api/v1/studies/{study['id']}", headers=H).json()
        assert view["enrolled"] == 0  # the place is free
        b, hb = _join(c, study["id"], pid="next")
        r = c.post(f"/api/v1/participants/{a}/consent", headers=ha, json={"agree": True})
        assert r.status_code == 409 and "expired" in r.json()["detail"]
        assert c.post(f"/api/v1/participants/{a}/begin", headers=ha).status_code == 409
        again, ha2 = _join(slow, study["id"], pid="slow")  # their page says so
        assert again == a
        assert c.get(f"/api/v1/participants/{a}", headers=ha2).json()["stage"] == "expired"
        results = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        assert {p["external_id"]: p["stage"] for p in results["participants"]} == {
            "slow": "expired", "next": "consent"}
        _age(tmp_path, b, hours=1)  # not yet
        assert c.post(f"/api/v1/participants/{b}/consent", headers=hb,
                      json={"agree": True}).status_code == 200
    with client(tmp_path, admin_token=ADMIN, run_worker=False, join_expire_s=0) as c:
        _age(tmp_path, b, hours=1000)  # 0: never
        assert c.get(f"/api/v1/participants/{b}", headers=hb).json()["stage"] == "instructions"


def _install_full_disk(tmp_path: Path, table: str) -> None:
    """Every insert into ``table`` fails as on a full disk (a trigger of the real database)."""
    if db_url(tmp_path).startswith("sqlite"):
        _sql(tmp_path, f"CREATE TRIGGER full_disk BEFORE INSERT ON {table} BEGIN "
                       "SELECT RAISE(ABORT, 'database or disk is full'); END")
    else:
        _sql(tmp_path,
             "CREATE FUNCTION full_disk() RETURNS trigger LANGUAGE plpgsql AS $$ BEGIN "
             "RAISE EXCEPTION 'could not extend file: No space left on device' "
             "USING ERRCODE = 'disk_full'; END $$",
             f"CREATE TRIGGER full_disk BEFORE INSERT ON {table} "
             "FOR EACH ROW EXECUTE FUNCTION full_disk()")


def _remove_full_disk(tmp_path: Path, table: str) -> None:
    if db_url(tmp_path).startswith("sqlite"):
        _sql(tmp_path, "DROP TRIGGER full_disk")
    else:
        _sql(tmp_path, f"DROP TRIGGER full_disk ON {table}", "DROP FUNCTION full_disk()")


def test_a_join_that_fails_in_the_middle_writes_nothing(tmp_path: Path) -> None:
    """The join's one transaction (the study's expiries, then the new participant) fails at
    its last write: a 503 page with Retry-After, and nothing of it stored."""
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, participants_per_condition=1, conditions=[{"selector": "random"}])
        old, h = _join(TestClient(c.app), study["id"], pid="old")
        _age(tmp_path, old, hours=3)  # the join expires it first, in the same transaction
        _install_full_disk(tmp_path, "participants")
        for params in ({"pid": "doomed"}, {}):
            r = c.get(f"/studies/{study['id']}/join", params=params, follow_redirects=False)
            assert r.status_code == 503 and int(r.headers["retry-after"]) > 0, r.text
            assert "nothing was" in r.text and "location" not in r.headers
            assert "tpq_resume" not in r.headers.get("set-cookie", "")
        assert _count(tmp_path, "participants") == 1
        assert _count(tmp_path, "participants", "WHERE stage = 'instructions'") == 1
        assert _count(tmp_path, "sessions") == 0
        _remove_full_disk(tmp_path, "participants")
        _join(c, study["id"], pid="doomed")
        assert _count(tmp_path, "participants", "WHERE stage = 'expired'") == 1


def test_a_begin_that_fails_in_the_middle_writes_nothing(tmp_path: Path) -> None:
    """The begin's one transaction (the session, the participant's stage, their trials) fails
    at the trials: no session is left behind, the participant is where they were."""
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, practice_queries=1)
        pid, h = _join(c, study["id"], pid="p")
        _install_full_disk(tmp_path, "trials")
        r = TestClient(c.app, raise_server_exceptions=False).post(
            f"/api/v1/participants/{pid}/begin", headers=h)
        assert r.status_code >= 500
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (0, 0)
        assert c.get(f"/api/v1/participants/{pid}", headers=h).json()["stage"] == "instructions"
        _remove_full_disk(tmp_path, "trials")
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200
        assert (_count(tmp_path, "sessions"), _count(tmp_path, "trials")) == (1, 1)

"""Studies on recruitment panels, through the real app on SQLite and PostgreSQL: a code per
outcome and the link back to the panel, time limits and inactivity limits that free a place
for a replacement (with the learning session stopped), the researcher's "returned", MTurk's
preview and submit form, and the framing headers of a study's participant pages."""

from __future__ import annotations

import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any
from urllib.parse import quote

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.studies.simulate import simulate_participant, simulate_study
from tests.app.test_studies import ADMIN, H, _join, _step, _study, _through_intro
from tests.sessions_support import TINY, client

PROLIFIC = "https://app.prolific.com/submissions/complete?cc={code}"
CODES = {"completed": "C1DONE", "declined": "C2NOCONSENT", "timed_out": "C3LATE"}
ONE = [{"selector": "random", "settings": TINY}]


def _me(c: TestClient, pid: str, h: dict[str, str]) -> dict[str, Any]:
    r = c.get(f"/api/v1/participants/{pid}", headers=h)
    assert r.status_code == 200, r.text
    return r.json()


def _view(c: TestClient, study: dict[str, Any]) -> dict[str, Any]:
    return c.get(f"/api/v1/studies/{study['id']}", headers=H).json()


def _session_status(c: TestClient, study: dict[str, Any], pid: str) -> str | None:
    results = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
    return next(p["session_status"] for p in results["participants"] if p["id"] == pid)


def test_panel_settings_are_validated(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        good = {"name": "s", "domain": "cart_pole", "conditions": [{"selector": "qbd"}],
                "participants_per_condition": 2, "max_queries": 5}
        for change, named in (({"completion_codes": {"finished": "X"}}, "finished"),
                              ({"completion_codes": {"completed": "has space"}}, "completed"),
                              ({"completion_codes": {"completed": ""}}, "completed"),
                              ({"frame_origins": ["https://a.example/path"]}, "frame_origins"),
                              ({"frame_origins": ["javascript:alert(1)"]}, "frame_origins"),
                              ({"frame_origins": ["https://a.example; script-src *"]},
                               "frame_origins"),
                              ({"frame_origins": "https://a.example"}, "frame_origins"),
                              ({"time_limit_s": 0}, "time_limit_s"),
                              ({"inactivity_limit_s": -5}, "inactivity_limit_s")):
            r = c.post("/api/v1/studies", headers=H, json=good | change)
            assert r.status_code == 422 and named in r.text, (change, r.text)
        assert c.get("/api/v1/studies", headers=H).json() == []
        r = c.post("/api/v1/studies", headers=H, json=good | {
            "completion_codes": {"completed": "C1"},
            "frame_origins": ["https://Worker.MTurk.com/", "https://worker.mturk.com",
                              "http://127.0.0.1:8001"],
            "time_limit_s": 3600, "inactivity_limit_s": 600})
        assert r.status_code == 201, r.text
        made = r.json()
        assert made["completion_codes"] == {"completed": "C1"}
        assert made["frame_origins"] == ["https://worker.mturk.com", "http://127.0.0.1:8001"]
        assert (made["time_limit_s"], made["inactivity_limit_s"]) == (3600, 600)


def test_each_outcome_gets_its_code_and_the_link_back(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=ONE, max_queries=1, consent="Agree?",
                       completion_url=PROLIFIC, completion_codes=CODES)
        # declined: the decline code, at once
        pid, h = _join(c, study["id"], PROLIFIC_PID="no", STUDY_ID="s", SESSION_ID="x1")
        assert _me(c, pid, h)["completion_code"] is None  # the path goes on: nothing yet
        c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": False})
        me = _me(c, pid, h)
        assert (me["stage"], me["completion_code"]) == ("declined", "C2NOCONSENT")
        assert me["completion_link"] == PROLIFIC.replace("{code}", "C2NOCONSENT")
        # completed: the completion code
        done = simulate_participant(c, study["id"], "yes", "noiseless", np.random.default_rng(1))
        assert done.completion_code == "C1DONE"
        # a study without codes: each participant's own random code, whatever the outcome
        lab = _study(c, conditions=ONE, max_queries=1, consent="Agree?")
        pid, h = _join(c, lab["id"])
        c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": False})
        me = _me(c, pid, h)
        export = c.get(f"/api/v1/studies/{lab['id']}/export", headers=H).json()
        assert me["completion_code"] == export["participants"][0]["completion_code"]
        assert len(me["completion_code"]) == 8 and me["completion_link"] is None
        assert export["participants"][0]["ended_at"]


@pytest.mark.slow
def test_a_participant_past_the_time_limit_is_replaced_and_the_quota_fills(
        tmp_path: Path) -> None:
    """One place, a 4 s limit: the first participant begins and abandons; the study is full
    until their time is up; then they are timed out (their session stopped, the time-out code
    on their page) and a replacement takes the place and completes it."""
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=ONE, participants_per_condition=1, max_queries=1,
                       time_limit_s=4, completion_url=PROLIFIC, completion_codes=CODES)
        gone, hg = _join(c, study["id"], pid="gone")
        joined = time.monotonic()  # after the join: their clock started before this
        _through_intro(c, gone, hg)
        _step(c, gone, hg)  # sees the first pair, then leaves
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "late"}, follow_redirects=False)
        assert r.status_code == 409 and "all the participants it needs" in r.text
        assert _view(c, study)["active"] == 1
        time.sleep(max(0.0, joined + 4.3 - time.monotonic()))
        # their own request marks them (lazily): the time-out code, and no more pairs
        me = _me(c, gone, hg)
        assert (me["stage"], me["completion_code"]) == ("timed_out", "C3LATE")
        assert me["completion_link"] == PROLIFIC.replace("{code}", "C3LATE")
        assert c.get(f"/api/v1/participants/{gone}/step", headers=hg).status_code == 409
        assert c.post(f"/api/v1/participants/{gone}/answer", headers=hg, json={
            "step": 0, "choice": "A", "response_ms": 5}).status_code == 409
        assert _session_status(c, study, gone) == "stopped"
        view = _view(c, study)
        assert (view["enrolled"], view["active"]) == (0, 0)  # the place is free
        done = simulate_participant(c, study["id"], "late", "noiseless", np.random.default_rng(2))
        assert done.completion_code == "C1DONE"
        view = _view(c, study)
        assert (view["completed"], view["conditions"][0]["target"]) == (1, 1)
        r = c.get(f"/studies/{study['id']}/join", params={"pid": "more"}, follow_redirects=False)
        assert r.status_code == 409  # filled


@pytest.mark.slow
def test_the_inactivity_limit_counts_from_the_last_step_forward(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, conditions=ONE, consent="Agree?", inactivity_limit_s=3)
        pid, h = _join(c, study["id"], pid="slow")
        time.sleep(1.8)
        c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": True})
        time.sleep(1.8)  # 3.6 s after the join, 1.8 s after the consent: still in
        assert _me(c, pid, h)["stage"] == "instructions"
        time.sleep(1.8)
        # the researcher's reads apply it too (Studies.expire_in)
        assert _view(c, study)["enrolled"] == 0
        assert _me(c, pid, h)["stage"] == "timed_out"
        assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 409


def test_the_researcher_marks_a_participant_returned(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, conditions=ONE, participants_per_condition=1, consent="Agree?")
        pid, h = _join(c, study["id"], pid="r1")
        _through_intro(c, pid, h)
        url = f"/api/v1/studies/{study['id']}/participants/{pid}"
        assert c.patch(url, json={"stage": "returned"}).status_code == 401
        assert c.patch(url, headers=h, json={"stage": "returned"}).status_code == 403
        assert c.patch(url, headers=H, json={"stage": "complete"}).status_code == 422
        assert c.patch(f"/api/v1/studies/{study['id']}/participants/nope", headers=H,
                       json={"stage": "returned"}).status_code == 404
        r = c.patch(url, headers=H, json={"stage": "returned"})
        assert r.status_code == 200 and (r.json()["enrolled"], r.json()["active"]) == (0, 0)
        assert c.patch(url, headers=H, json={"stage": "returned"}).status_code == 200  # again
        me = _me(c, pid, h)
        assert (me["stage"], me["completion_code"], me["completion_link"]) == (
            "returned", None, None)
        assert _session_status(c, study, pid) == "stopped"
        other, ho = _join(c, study["id"], pid="r2")  # the freed place
        c.post(f"/api/v1/participants/{other}/consent", headers=ho, json={"agree": False})
        r = c.patch(f"/api/v1/studies/{study['id']}/participants/{other}", headers=H,
                    json={"stage": "returned"})
        assert r.status_code == 409 and "declined" in r.text


def test_mturk_preview_enrols_nobody_and_the_accepted_worker_gets_the_submit_form(
        tmp_path: Path) -> None:
    sandbox = "https://workersandbox.mturk.com"
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        study = _study(c, conditions=ONE, consent="Agree?", frame_origins=[sandbox],
                       instructions="Pick the run that **climbs** the hill.",
                       completion_codes={"declined": "NOPE"})
        r = c.get(f"/studies/{study['id']}/join", follow_redirects=False, params={
            "assignmentId": "ASSIGNMENT_ID_NOT_AVAILABLE", "hitId": "H1",
            "turkSubmitTo": sandbox})
        assert r.status_code == 200 and "<strong>climbs</strong>" in r.text
        assert "preview" in r.text.lower()
        assert _view(c, study)["enrolled"] == 0
        assert c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()[
            "participants"] == []
        pid, h = _join(c, study["id"], workerId="W1", assignmentId="A1", hitId="H1",
                       turkSubmitTo=sandbox)
        assert _me(c, pid, h)["completion_form"] is None
        c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": False})
        me = _me(c, pid, h)
        assert me["completion_form"] == {"action": sandbox + "/mturk/externalSubmit",
                                         "fields": {"assignmentId": "A1", "code": "NOPE"}}
        # a turkSubmitTo that is not one of the study's origins gets no form
        pid, h = _join(c, study["id"], workerId="W2", assignmentId="A2",
                       turkSubmitTo="https://evil.example")
        c.post(f"/api/v1/participants/{pid}/consent", headers=h, json={"agree": False})
        assert _me(c, pid, h)["completion_form"] is None


def _csp(r: Any) -> dict[str, list[str]]:
    out = {}
    for part in r.headers["content-security-policy"].split(";"):
        name, *sources = part.split()
        out[name] = sources
    return out


def test_only_a_studys_participant_pages_may_be_framed_by_its_origins(tmp_path: Path) -> None:
    mturk = ["https://worker.mturk.com", "https://workersandbox.mturk.com"]
    with client(tmp_path, admin_token=ADMIN, run_worker=False, join_rate=0) as c:
        framed = _study(c, conditions=ONE, practice_queries=1, frame_origins=mturk)
        plain = _study(c, conditions=ONE, practice_queries=1)
        mine, hm = _join(c, framed["id"], workerId="W1", assignmentId="A1")
        theirs, ht = _join(c, plain["id"], pid="p1")
        _through_intro(c, mine, hm)
        step = _step(c, mine, hm)  # the practice pair: a trial of the participant
        player = f"/viser-client/index.html?playbackPath={quote(step['replay_url'], safe='')}"
        for url in (f"/participate/{mine}", f"/studies/{framed['id']}/join", player):
            r = c.get(url, follow_redirects=False)
            csp = _csp(r)
            assert csp["frame-ancestors"] == ["'self'", *mturk], url
            assert csp["form-action"] == ["'self'", *mturk], url
            assert "x-frame-options" not in r.headers, url
        assert "script-src" in _csp(c.get(player))  # the player keeps its own policy
        for url in (f"/participate/{theirs}", f"/studies/{plain['id']}/join", "/admin", "/",
                    f"/api/v1/participants/{mine}", "/viser-client/index.html",
                    "/participate/nobody"):
            r = c.get(url, follow_redirects=False, headers=hm if "api" in url else {})
            csp = _csp(r)
            assert csp["frame-ancestors"] == ["'self'"] and csp["form-action"] == ["'self'"], url
            assert r.headers["x-frame-options"] == "SAMEORIGIN", url


@pytest.mark.slow
def test_simulated_participants_who_abandon_are_replaced_until_the_quota_fills(
        tmp_path: Path) -> None:
    """``tpq study simulate --abandon``: participant 0 leaves (seed 6, rate 0.4: the others
    stay); a replacement, ``sim-6-3``, takes a place, and the study's inactivity limit frees
    the one that was left (the last of the others waits for it), so that all three places are
    completed."""
    with client(tmp_path, admin_token=ADMIN) as c:
        # 4 questions: one who leaves after 0-3 answers has left; 3 s without an answer frees
        # their place (and is far more than the learner takes to pose a pair here)
        study = _study(c, conditions=ONE, participants_per_condition=3, max_queries=4,
                       inactivity_limit_s=3)
        done = simulate_study(lambda: nullcontext(c), study["id"], 3, noise="noiseless",
                              seed=6, concurrency=1, abandon=0.4)
        assert [(p.external_id, p.abandoned) for p in done] == [
            ("sim-6-0", True), ("sim-6-3", False), ("sim-6-1", False), ("sim-6-2", False)]
        view = _view(c, study)
        assert (view["completed"], view["enrolled"]) == (3, 3)
        results = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        stages = {p["external_id"]: p["stage"] for p in results["participants"]}
        assert stages == {"sim-6-0": "timed_out", "sim-6-1": "complete",
                          "sim-6-2": "complete", "sim-6-3": "complete"}


def test_a_participants_data_is_deleted_on_request_and_the_deletion_logged(
        tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=ONE, participants_per_condition=1, practice_queries=1)
        pid, h = _join(c, study["id"], PROLIFIC_PID="private-5f3a", SESSION_ID="sess-77")
        _through_intro(c, pid, h)
        step = _step(c, pid, h)
        assert c.post(f"/api/v1/participants/{pid}/answer", headers=h, json={
            "step": step["step"], "choice": "A", "response_ms": 700}).status_code == 200
        _step(c, pid, h)  # the first question, posed by the learner
        (before,) = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()[
            "participants"]
        sid = before["session"]["session"]["id"]
        url = f"/api/v1/studies/{study['id']}/participants/{pid}"
        assert c.delete(url).status_code == 401
        assert c.delete(url, headers=h).status_code == 403
        assert c.delete(f"/api/v1/studies/nope/participants/{pid}", headers=H).status_code == 404
        r = c.delete(url, headers=H, params={"requested_by": "admin, email of 20 Dec"})
        assert r.status_code == 204
        assert c.delete(url, headers=H).status_code == 404  # gone already
        assert c.get(f"/api/v1/participants/{pid}", headers=h).status_code == 404
        assert c.get(f"/api/v1/sessions/{sid}", headers=H).status_code == 404
        export = c.get(f"/api/v1/studies/{study['id']}/export", headers=H)
        assert export.json()["participants"] == []
        (log,) = export.json()["deletions"]
        assert (log["participant"], log["number"], log["requested_by"]) == (
            pid, 0, "admin, email of 20 Dec") and log["deleted_at"]
        assert "private-5f3a" not in export.text and "sess-77" not in export.text
        csv_text = c.get(f"/api/v1/studies/{study['id']}/answers.csv", headers=H).text
        assert pid not in csv_text and "private-5f3a" not in csv_text
        # the place is free, and the next participant's number is a new one
        _join(c, study["id"], pid="next")
        (p,) = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()["participants"]
        assert p["number"] == 1


def test_the_abandonment_rate_is_a_rate(capsys: Any) -> None:
    from app.cli import main

    for bad in ("1", "-0.1", "often"):
        try:
            main(["study", "simulate", "--study", "x", "--participants", "1", "--abandon", bad])
        except SystemExit as exc:
            assert exc.code == 2
        else:
            raise AssertionError(f"--abandon {bad} was taken")
        assert f"expected a rate in [0, 1), got '{bad}'" in capsys.readouterr().err

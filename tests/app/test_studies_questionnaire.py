"""Questionnaires through the real app, on SQLite and on PostgreSQL: the items validated when
the study is created, shown as a stage of their own before and after the tasks, the answers
validated (a 422 naming the item and the value, nothing stored), stored once, and in the
questionnaire CSV and the export."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

from app.studies.results import QUESTIONNAIRE_COLUMNS
from tests.app.test_studies import ADMIN, H, _count, _join, _step, _study
from tests.sessions_support import TINY, client

QUESTIONS: list[dict[str, Any]] = [
    {"id": "age_band", "kind": "choice", "text": "Your age", "when": "before",
     "options": ["18-29", "30-49", "50+"], "required": True},
    {"id": "difficulty", "kind": "likert", "text": "How hard was it?", "when": "after",
     "scale": 5, "anchors": ["very easy", "very hard"], "required": True},
    {"id": "how", "kind": "text", "text": "How did you decide?", "when": "after"},
]


def test_bad_items_are_refused_when_the_study_is_created(tmp_path: Path) -> None:
    base = {"name": "q", "domain": "mountain_car",
            "conditions": [{"selector": "random", "settings": TINY}],
            "participants_per_condition": 1, "max_queries": 2}
    bad = [
        ([QUESTIONS[0], QUESTIONS[0]], "'age_band' is used twice"),
        ([{"id": "x", "kind": "choice", "text": "?"}], "a choice needs its options"),
        ([{"id": "x", "kind": "likert", "text": "?"}], "states its scale"),
        ([{"id": "x", "kind": "text", "text": "?", "options": ["a", "b"]}], "only a choice"),
        ([{"id": "x", "kind": "likert", "text": "?", "scale": 40}], "less than or equal to 11"),
        ([{"id": "x y", "kind": "text", "text": "?"}], "should match pattern"),
        ([{"id": "x", "kind": "text", "text": "?" * 2001}], "at most 2000 characters"),
        ([{"id": "x", "kind": "text", "text": "?", "when": "during"}], "'before' or 'after'"),
    ]
    with client(tmp_path, admin_token=ADMIN, run_worker=False) as c:
        for questions, message in bad:
            r = c.post("/api/v1/studies", headers=H, json=base | {"questions": questions})
            assert r.status_code == 422 and message in r.text, (questions, r.text)
        r = c.post("/api/v1/studies", headers=H, json=base | {"questions": QUESTIONS})
        assert r.status_code == 201 and [q["id"] for q in r.json()["questions"]] == [
            "age_band", "difficulty", "how"]


def test_questionnaires_before_and_after_the_tasks(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "random", "settings": TINY}], max_queries=2,
                       consent="ok?", questions=QUESTIONS)
        pid, h = _join(c, study["id"], pid="panel-7")
        url = f"/api/v1/participants/{pid}"
        assert c.post(f"{url}/questionnaire", headers=h,
                      json={"answers": {"age_band": "18-29"}}).status_code == 409  # consent first
        assert c.post(f"{url}/consent", headers=h, json={"agree": True}).status_code == 200
        me = c.get(url, headers=h).json()
        assert me["stage"] == "questionnaire" and me["questionnaire"] == "before"
        assert [q["id"] for q in me["questions"]] == ["age_band"]
        r = c.post(f"{url}/begin", headers=h)
        assert r.status_code == 409 and "questionnaire" in r.text
        for answers, message in [({}, "'age_band' needs an answer"),
                                 ({"age_band": "12"}, "'12' is not one of its options"),
                                 ({"age_band": 3}, "3 is not one of its options"),
                                 ({"age_band": "18-29", "difficulty": 2},
                                  "no question 'difficulty' to answer now")]:
            r = c.post(f"{url}/questionnaire", headers=h, json={"answers": answers})
            assert r.status_code == 422 and message in r.text, r.text
        assert _count(tmp_path, "questionnaires") == 0  # nothing of a refused answer
        r = c.post(f"{url}/questionnaire", headers=h, json={"answers": {"age_band": "30-49"}})
        assert r.status_code == 200 and r.json()["stage"] == "instructions"
        again = c.post(f"{url}/questionnaire", headers=h, json={"answers": {"age_band": "30-49"}})
        assert again.status_code == 200  # the same answers again
        other = c.post(f"{url}/questionnaire", headers=h, json={"answers": {"age_band": "50+"}})
        assert other.status_code == 409
        assert c.post(f"{url}/begin", headers=h).status_code == 200
        for _ in range(2):
            step = _step(c, pid, h)
            r = c.post(f"{url}/answer", headers=h,
                       json={"step": step["step"], "choice": "A", "response_ms": 700})
            assert r.status_code == 200, r.text
        assert r.json()["stage"] == "questionnaire"
        me = c.get(url, headers=h).json()
        assert (me["stage"], me["questionnaire"], me["completion_code"]) == (
            "questionnaire", "after", None)
        for answers, message in [({"how": "by eye"}, "'difficulty' needs an answer"),
                                 ({"difficulty": 6}, "6 is not a point of its scale 1 … 5"),
                                 ({"difficulty": "3"}, "'3' is not a point of its scale"),
                                 ({"difficulty": 3, "how": 4}, "4 is not a text")]:
            r = c.post(f"{url}/questionnaire", headers=h, json={"answers": answers})
            assert r.status_code == 422 and message in r.text, r.text
        r = c.post(f"{url}/questionnaire", headers=h, json={"answers": {
            "difficulty": 4, "how": "  =the pole, mostly  "}})
        assert r.status_code == 200 and r.json()["stage"] == "complete"
        assert r.json()["completion_code"]
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{study['id']}/questionnaire.csv", headers=H).text)))
        assert tuple(rows[0]) == QUESTIONNAIRE_COLUMNS
        assert [(r["part"], r["question"], r["kind"], r["value"]) for r in rows] == [
            ("after", "difficulty", "likert", "4"), ("after", "how", "text", "'=the pole, mostly"),
            ("before", "age_band", "choice", "30-49")]
        assert {r["external_id"] for r in rows} == {"panel-7"}
        (person,) = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()[
            "participants"]
        assert {q["part"]: q["answers"] for q in person["questionnaires"]} == {
            "before": {"age_band": "30-49"},
            "after": {"difficulty": 4, "how": "=the pole, mostly"}}


def test_how_each_step_was_watched_is_stored_and_in_the_csv(tmp_path: Path) -> None:
    """The page's measurements sent with an answer: validated (422, nothing stored), kept once
    per step (an answer sent again does not change them), in the answers' CSV; min_view_s is
    validated and handed to the page."""
    with client(tmp_path, admin_token=ADMIN) as c:
        base = {"conditions": [{"selector": "random", "settings": TINY}], "max_queries": 2,
                "practice_queries": 1}
        r = c.post("/api/v1/studies", headers=H, json={
            "name": "x", "domain": "mountain_car", "participants_per_condition": 1,
            "min_view_s": 601, **base})
        assert r.status_code == 422 and "min_view_s" in r.text
        study = _study(c, min_view_s=2.5, **base)
        assert study["min_view_s"] == 2.5
        pid, h = _join(c, study["id"], pid="watcher")
        url = f"/api/v1/participants/{pid}"
        assert c.post(f"{url}/begin", headers=h).status_code == 200
        assert c.get(url, headers=h).json()["min_view_s"] == 2.5
        step = _step(c, pid, h)
        answer = {"step": step["step"], "choice": "A", "response_ms": 3000}
        for bad in ({"replays": -1}, {"hidden_ms": "12"}, {"played_a": "yes"},
                    {"played_b": 1}, {"watched": True}):
            r = c.post(f"{url}/answer", headers=h, json=answer | bad)
            assert r.status_code == 422, (bad, r.text)
        assert _count(tmp_path, "answer_views") == 0
        watched = {"played_a": True, "played_b": False, "replays": 2, "hidden_ms": 1500}
        assert c.post(f"{url}/answer", headers=h, json=answer | watched).status_code == 200
        assert c.post(f"{url}/answer", headers=h, json=answer | watched | {
            "replays": 9}).status_code == 200  # the same answer again: the first kept
        step = _step(c, pid, h)
        assert c.post(f"{url}/answer", headers=h, json={  # sent without them
            "step": step["step"], "choice": "B", "response_ms": 2600}).status_code == 200
        step = _step(c, pid, h)
        assert c.post(f"{url}/answer", headers=h, json={
            "step": step["step"], "choice": "A", "response_ms": 2700,
            "hidden_ms": 0}).status_code == 200
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{study['id']}/answers.csv", headers=H).text)))
        assert [(r["step"], r["played_a"], r["played_b"], r["replays"], r["hidden_ms"])
                for r in rows] == [("0", "1", "0", "2", "1500"), ("1", "", "", "", ""),
                                   ("2", "", "", "", "0")]
        (person,) = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()[
            "participants"]
        assert person["viewing"]["0"] == watched

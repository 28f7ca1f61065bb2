"""Attention checks without a target policy, instructed-response items and screening out, on
SQLite and on PostgreSQL: a study of a Gymnasium task without target weights gets identical
checks and instructed items, a careless participant is screened out from the second check on
(their place is freed), and a participant who follows the instructions completes; shared
calibration pairs and Krippendorff's α of the answers to them."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest

from app.studies.simulate import simulate_participant
from core.agreement import ANSWER_CODES, krippendorff_alpha
from tests.app.test_studies import ADMIN, H, _join, _step
from tests.sessions_support import TINY, client

GYM = "gymnasium:Acrobot-v1"  # no target weights: no target-vs-uniform check


def _body(**over: object) -> dict:
    return {"name": "no target", "domain": GYM,
            "conditions": [{"selector": "random", "settings": TINY}],
            "participants_per_condition": 2, "max_queries": 3, "check_rate": 1.0,
            "seed": 11} | over


def _participant(c, study_id: str, pid_name: str, careful: bool,
                 joined: tuple[str, dict[str, str]] | None = None) -> list:
    """Through the steps, answering "A", or, if ``careful``, as one who looks and reads
    ("can't tell" to one run shown twice, the instructed answer); returns the steps seen and
    the last stage."""
    pid, h = joined or _join(c, study_id, pid=pid_name)
    assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200
    seen: list = []
    while True:
        step = _step(c, pid, h)
        seen.append(step)
        runs = step["trajectories"]
        choice = "A"
        if careful:
            choice = step["instructed_choice"] or ("equal" if runs[0] == runs[1] else "A")
        r = c.post(f"/api/v1/participants/{pid}/answer", headers=h,
                   json={"step": step["step"], "choice": choice, "response_ms": 800})
        assert r.status_code == 200, r.text
        if r.json()["stage"] != "tasks":
            return seen + [r.json()["stage"]]


@pytest.mark.slow
def test_checks_on_a_domain_without_a_target(tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        for kinds, message in ((["target_vs_uniform"], "has none"),
                               (["identical", "identical"], "names a kind twice"),
                               (["trick"], "'target_vs_uniform', 'identical' or 'instructed'")):
            r = c.post("/api/v1/studies", headers=H, json=_body(check_kinds=kinds))
            assert r.status_code == 422 and message in r.text, r.text
        default = c.post("/api/v1/studies", headers=H, json=_body()).json()
        assert default["check_kinds"] == ["identical"]
        study = c.post("/api/v1/studies", headers=H, json=_body(
            check_kinds=["identical", "instructed"], screen_out=True,
            min_check_pass=0.75)).json()
        assert study["screen_out"] and study["check_kinds"] == ["identical", "instructed"]

        # one who follows the instructions and looks: every check passed, complete
        assert _participant(c, study["id"], "careful", careful=True)[-1] == "complete"
        # one who answers A to everything: screened out at the second check
        pid, h = _join(c, study["id"], pid="careless")
        stages = _participant(c, study["id"], "careless", careful=False, joined=(pid, h))
        seen = stages[:-1]
        r_stage = stages[-1]
        assert r_stage == "screened_out"
        instructed = [s for s in seen if s["instruction"] is not None]
        if instructed:  # the second check asked for something other than A
            assert instructed[0]["instructed_choice"] in ("B", "equal")
            assert "please answer" in instructed[0]["instruction"]
        me = c.get(f"/api/v1/participants/{pid}", headers=h).json()
        # the path has ended: the outcome's code (the participant's own, none being configured)
        assert me["stage"] == "screened_out" and me["completion_code"]
        assert c.get(f"/api/v1/participants/{pid}/step", headers=h).status_code == 409
        view = c.get(f"/api/v1/studies/{study['id']}", headers=H).json()
        assert view["conditions"][0]["enrolled"] == 1  # the place is free for someone else
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{study['id']}/answers.csv", headers=H).text)))
        checks = [(r["external_id"], r["check_kind"], r["passed"]) for r in rows
                  if r["check"] == "1"]
        assert [k for e, k, _ in checks if e == "careful"] == ["identical", "instructed"]
        assert all(p == "1" for e, _, p in checks if e == "careful")
        assert [(k, p) for e, k, p in checks if e == "careless"] == [
            ("identical", "0"), ("instructed", "0")]


@pytest.mark.slow
def test_calibration_pairs_are_shared_and_their_agreement_is_krippendorffs_alpha(
        tmp_path: Path) -> None:
    """Every participant, in either condition (with other learner settings), gets the same two
    calibration pairs before the first question; they are neither checks nor learning answers;
    the results and the export give α of the answers (A = 1, can't tell = ½, B = 0)."""
    answers = {"p1": ["A", "B"], "p2": ["A", "B"], "p3": ["A", "equal"], "p4": ["B", "skip"]}
    with client(tmp_path, admin_token=ADMIN) as c:
        r = c.post("/api/v1/studies", headers=H, json={
            "name": "calibrated", "domain": "mountain_car", "seed": 4,
            "conditions": [{"selector": "random", "settings": TINY},
                           {"selector": "qbd", "settings": TINY | {"n_candidates": 4}}],
            "participants_per_condition": 2, "max_queries": 1, "calibration_pairs": 2})
        assert r.status_code == 201 and r.json()["calibration_pairs"] == 2
        study = r.json()
        pairs = []
        for name, mine in answers.items():
            pid, h = _join(c, study["id"], pid=name)
            assert c.post(f"/api/v1/participants/{pid}/begin", headers=h).status_code == 200
            shown = []
            for choice in [*mine, "A"]:
                step = _step(c, pid, h)
                shown.append(step["trajectories"])
                assert c.post(f"/api/v1/participants/{pid}/answer", headers=h, json={
                    "step": step["step"], "choice": choice,
                    "response_ms": 600}).status_code == 200
            pairs.append(shown[:2])
        assert all(p == pairs[0] for p in pairs)  # the same two pairs for everyone
        res = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        assert all(p["answers"] == 1 and p["checks_answered"] == 0 for p in res["participants"])
        coded = np.array([[ANSWER_CODES.get(a, np.nan) for a in mine]
                          for mine in answers.values()])
        cal = res["calibration"]
        assert cal["pairs"] == 2 and cal["overall"]["raters"] == 4
        assert cal["overall"]["alpha"] == krippendorff_alpha(coded, "interval")
        assert cal["overall"]["alpha_nominal"] == krippendorff_alpha(coded, "nominal")
        by_condition = {p["external_id"]: p["condition"] for p in res["participants"]}
        for cond in cal["conditions"]:
            rows = coded[[by_condition[n] == cond["index"] for n in answers]]
            assert cond["raters"] == len(rows) == 2
            assert cond["alpha"] == krippendorff_alpha(rows, "interval")
        everything = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        assert everything["calibration"] == cal
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{study['id']}/answers.csv", headers=H).text)))
        assert [(r["step"], r["calibration"], r["check"], r["practice"]) for r in rows
                if r["external_id"] == "p3"] == [("0", "1", "0", "0"), ("1", "1", "0", "0"),
                                                 ("2", "0", "0", "0")]


def test_simulated_participants_follow_instructions_and_answer_questionnaires(
        tmp_path: Path) -> None:
    """``tpq study simulate``'s participant: instructed items answered as instructed (so never
    screened out), both questionnaires answered, to the completion code."""
    with client(tmp_path, admin_token=ADMIN) as c:
        r = c.post("/api/v1/studies", headers=H, json={
            "name": "rehearsal", "domain": "mountain_car", "seed": 2,
            "conditions": [{"selector": "random", "settings": TINY}],
            "participants_per_condition": 1, "max_queries": 3, "check_rate": 1.0,
            "check_kinds": ["instructed"], "screen_out": True, "min_check_pass": 1.0,
            "questions": [{"id": "age", "kind": "choice", "text": "Age", "when": "before",
                           "options": ["young", "old"], "required": True},
                          {"id": "hard", "kind": "likert", "text": "Hard?", "scale": 7,
                           "required": True}]})
        assert r.status_code == 201, r.text
        done = simulate_participant(c, r.json()["id"], "sim-0", "mistake",
                                    np.random.default_rng(1))
        assert done.completion_code and done.steps == 3 + 2
        res = c.get(f"/api/v1/studies/{r.json()['id']}/results", headers=H).json()
        (p,) = res["participants"]
        assert (p["stage"], p["checks_answered"], p["checks_passed"]) == ("complete", 2, 2)
        rows = list(csv.DictReader(io.StringIO(c.get(
            f"/api/v1/studies/{r.json()['id']}/questionnaire.csv", headers=H).text)))
        assert [(r["question"], r["value"]) for r in rows] == [("hard", "4"), ("age", "young")]

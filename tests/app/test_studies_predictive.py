"""The predictive learning curve through the real app, on SQLite and on PostgreSQL: every
learning answer's predictive probability, recomputed from the exported posteriors with
core.predictive alone; kept once computed; the same in the results, the CSV and the export;
per-condition means; a session's GET /policy, on a domain without a target policy."""

from __future__ import annotations

import csv
import io
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from app.domains import get_domain
from app.studies.simulate import simulate_participant
from core.model import LearnerConfig, Posterior, Query
from core.predictive import probability_of_a, running_scores, selected_from
from tests.app.test_studies import ADMIN, H, _count, _study
from tests.sessions_support import TINY, answer, client, current_query, new_session, poll


def _finished_export(c: TestClient, sid: str) -> dict:
    poll(c, f"/api/v1/sessions/{sid}/export", H,
         lambda r: r.json()["session"]["status"] == "finished")
    return c.get(f"/api/v1/sessions/{sid}/export?posterior=true", headers=H).json()


def _recomputed(export: dict) -> list[float]:
    """P(A) of every answered query from the exported rows, by core.predictive alone."""
    s = export["session"]
    domain, config = get_domain(s["domain"]), LearnerConfig.from_dict(s["settings"])
    snaps = {x["n_answers"]: Posterior.from_dict(x["posterior"]) for x in export["snapshots"]}
    qs = [Query.from_dict({"start": q["start_state"], "states": [t["states"] for t in
                                                                 q["trajectories"]],
                           "actions": [t["actions"] for t in q["trajectories"]],
                           "thetas": q["thetas"]}) for q in export["queries"]]
    choices = [q["answer"]["choice"] for q in export["queries"]]
    out = []
    for n, q in enumerate(export["queries"]):
        m = n if q["provisional"] is None else q["provisional"]["base_answers"]
        post = selected_from(domain, config, s["seed"], snaps[m], qs[m:n], choices[m:n])
        out.append(probability_of_a(domain, config, post, qs[n], s["seed"], n))
    return out


@pytest.mark.slow
def test_every_answer_is_predicted_before_it_and_the_curves_agree_everywhere(
        tmp_path: Path) -> None:
    with client(tmp_path, admin_token=ADMIN) as c:
        study = _study(c, conditions=[{"selector": "qbd", "settings": TINY},
                                      {"selector": "random", "settings": TINY}],
                       max_queries=4, practice_queries=1, check_rate=0.25)
        for i in range(3):
            simulate_participant(c, study["id"], f"sim-{i}", "mistake",
                                 np.random.default_rng(i))
        results = poll(c, f"/api/v1/studies/{study['id']}/results", H,
                       lambda r: r.json()["predictive"]["pending"] == 0).json()
        pred = results["predictive"]
        by_id = {p["id"]: p for p in results["participants"]}
        assert set(pred["participants"]) == set(by_id)
        rows = list(csv.DictReader(io.StringIO(
            c.get(f"/api/v1/studies/{study['id']}/answers.csv", headers=H).text)))
        everything = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        kept = _count(tmp_path, "predictions")
        for pid, curve in pred["participants"].items():
            sid = by_id[pid]["session_id"]
            export = _finished_export(c, sid)
            p_a = _recomputed(export)
            choices = [q["answer"]["choice"] for q in export["queries"]]
            scored = [(n + 1, p if ch == "A" else 1 - p, *running_scores(p_a, choices)[n])
                      for n, (p, ch) in enumerate(zip(p_a, choices, strict=True)) if ch in ("A", "B")]
            assert [(x["n_answers"], x["p_answer"], x["accuracy"], x["mean_log"])
                    for x in curve["curve"]] == scored
            assert all(0.0 < x["p_answer"] < 1.0 for x in curve["curve"])
            mine = [r for r in rows if r["participant"] == pid and r["query_index"] != ""]
            assert [r["predictive_p_answer"] for r in mine] == [
                repr(p if ch == "A" else 1 - p) if ch in ("A", "B") else ""
                for p, ch in zip(p_a, choices, strict=True)]
            assert all(r["predictive_p_answer"] == "" for r in rows
                       if r["participant"] == pid and r["query_index"] == "")
            (person,) = [p for p in everything["participants"] if p["id"] == pid]
            assert [x["p_a"] for x in person["predictions"]] == p_a
        # computed once, kept: another read computes nothing and reads the same
        assert kept == sum(len(p["curve"]) for p in pred["participants"].values()) + sum(
            1 for r in rows if r["query_index"] != "" and r["choice"] not in ("A", "B"))
        again = c.get(f"/api/v1/studies/{study['id']}/results", headers=H).json()
        assert again["predictive"] == pred and _count(tmp_path, "predictions") == kept
        # each condition's mean ± s.e. of its participants' running scores
        for cond in pred["conditions"]:
            members = [pred["participants"][p["id"]]["curve"] for p in results["participants"]
                       if p["condition"] == cond["index"] and not p["excluded"]]
            assert cond["participants"] == len(members)
            for point in cond["curve"]:
                accs = [x["accuracy"] for m in members for x in m if
                        x["n_answers"] == point["n_answers"]]
                assert point["count"] == len(accs)
                assert point["accuracy"] == np.mean(accs)
                assert (point["accuracy_se"] is None) == (len(accs) < 2)


@pytest.mark.slow
def test_the_predictive_curve_needs_no_target_policy(tmp_path: Path) -> None:
    """A session on a Gymnasium task without target weights (so no return curve's scale and
    no automated expert) still gets its predictive curve in GET /policy; "can't tell" is
    predicted but not scored."""
    with client(tmp_path, admin_token=ADMIN) as c:
        sid, h, _ = new_session(c, domain="gymnasium:Acrobot-v1", selector="random",
                                max_queries=3)
        for choice in ("A", "B", "equal"):
            q = current_query(c, sid, h)
            assert answer(c, sid, h, q["id"], choice).status_code == 200
        poll(c, f"/api/v1/sessions/{sid}", h, lambda r: r.json()["status"] == "finished")
        # each read scores what its budget allows (1 s), the next one goes on
        pol = poll(c, f"/api/v1/sessions/{sid}/policy", h,
                   lambda r: r.json()["predictive"]["pending"] == 0).json()
        assert pol["reference_returns"] is None
        assert [x["n_answers"] for x in pol["predictive"]["curve"]] == [1, 2]
        assert pol["predictive"]["pending"] == 0
        assert _count(tmp_path, "predictions") == 3


@pytest.mark.slow
def test_a_provisional_query_is_predicted_from_the_draws_it_was_selected_from(
        tmp_path: Path) -> None:
    """A person faster than the sampler (each answer the moment its query appears): the
    provisional queries' predictions come from their base posterior reweighted by the answers
    since, as the learner chose them (recomputed from the export alone)."""
    slow = TINY | dict(smc=False, n_chains=8, n_warmup=60, n_samples=20, n_leapfrog=8,
                       n_references=4, n_rollouts_per_reference=8, n_candidates=8)
    choices = ["A", "B", "B", "A", "skip", "A"]
    with client(tmp_path, compute_workers=2) as c:
        sid, h, _ = new_session(c, selector="ebc", seed=3, max_queries=len(choices),
                                settings=slow)
        for choice in choices:
            q = current_query(c, sid, h)
            assert answer(c, sid, h, q["id"], choice).status_code == 200
        poll(c, f"/api/v1/sessions/{sid}", h, lambda r: r.json()["status"] == "finished")
        export = c.get(f"/api/v1/sessions/{sid}/export?posterior=true", headers=h).json()
        assert sum(q["provisional"] is not None for q in export["queries"]) >= 2
        pol = poll(c, f"/api/v1/sessions/{sid}/policy", h,
                   lambda r: r.status_code == 200 and r.json()["predictive"]["pending"] == 0)
        p_a = _recomputed(export)
        scored = [(n + 1, p if ch == "A" else 1 - p) for n, (p, ch)
                  in enumerate(zip(p_a, choices, strict=True)) if ch in ("A", "B")]
        assert [(x["n_answers"], x["p_answer"]) for x in pol.json()["predictive"]["curve"]] \
            == scored

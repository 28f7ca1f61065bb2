"""The REST contract (README.md, "REST API") against the real app on a real SQLite file
(TestClient)."""

from __future__ import annotations

import hashlib
import threading

import numpy as np
import pytest
from sqlalchemy import create_engine, text

from app.domains import get_domain
from app.experiments.references import reference_returns
from tests.sessions_support import (
    TINY,
    answer,
    client,
    current_query,
    db_url,
    finished,
    new_session,
    poll,
)

API = "/api/v1/sessions"


@pytest.fixture
def c(tmp_path):
    with client(tmp_path) as c:
        yield c


def _counts(tmp_path) -> dict[str, int]:
    e = create_engine(db_url(tmp_path))
    with e.connect() as conn:
        out = {t: conn.execute(text(f"SELECT COUNT(*) FROM {t}")).scalar()
               for t in ("sessions", "queries", "responses", "posterior_snapshots")}
    e.dispose()
    return out


def test_create_returns_201_with_id_and_token_stored_only_hashed(c, tmp_path):
    sid, _, body = new_session(c)
    assert body["status"] == "active" and body["answers"] == 0 and body["settings"]["n_chains"] == 2
    e = create_engine(db_url(tmp_path))
    with e.connect() as conn:
        stored = conn.execute(text("SELECT token_hash FROM sessions WHERE id = :i"), {"i": sid}).scalar()
    e.dispose()
    assert stored == hashlib.sha256(body["token"].encode()).hexdigest() and body["token"] not in stored


def test_query_has_the_contract_shape(c):
    sid, h, _ = new_session(c)
    q = current_query(c, sid, h)
    d = get_domain("mountain_car")
    assert q["index"] == 0 and len(q["start_state"]) == d.state_dim
    assert len(q["trajectories"]) == 2
    for t in q["trajectories"]:
        assert np.asarray(t["states"]).shape == (d.K + 1, d.state_dim)
        assert np.asarray(t["actions"]).shape == (d.K,)
        assert t["states"][0] == q["start_state"]
    state = c.get(f"{API}/{sid}", headers=h).json()
    assert state["current_query_id"] == q["id"] and state["answers"] == 0


def test_query_is_202_while_being_prepared(tmp_path):
    with client(tmp_path, run_worker=False) as c:  # no worker: the first query never comes
        sid, h, _ = new_session(c)
        r = c.get(f"{API}/{sid}/query", headers=h)
        assert r.status_code == 202 and r.json()["status"] == "preparing"
        assert c.get(f"{API}/{sid}", headers=h).json()["current_query_id"] is None
        assert c.get(f"{API}/{sid}/policy", headers=h).status_code == 202


def test_answer_then_next_query(c):
    sid, h, _ = new_session(c)
    q0 = current_query(c, sid, h)
    r = answer(c, sid, h, q0["id"], "B", 987)
    assert r.status_code == 200
    assert r.json() | {"answered_at": None} == {
        "query_id": q0["id"], "index": 0, "choice": "B", "response_ms": 987, "answered_at": None}
    q1 = current_query(c, sid, h)
    assert q1["index"] == 1 and q1["id"] != q0["id"]
    assert c.get(f"{API}/{sid}", headers=h).json()["answers"] == 1


def test_same_answer_twice_counts_once_with_the_same_body(c, tmp_path):
    sid, h, _ = new_session(c)
    q0 = current_query(c, sid, h)
    first = answer(c, sid, h, q0["id"], "A", 10)
    again = answer(c, sid, h, q0["id"], "A", 99)
    assert first.status_code == again.status_code == 200 and again.json() == first.json()
    assert c.get(f"{API}/{sid}", headers=h).json()["answers"] == 1
    assert _counts(tmp_path)["responses"] == 1


def test_a_different_answer_to_an_answered_query_is_409(c, tmp_path):
    sid, h, _ = new_session(c)
    q0 = current_query(c, sid, h)
    assert answer(c, sid, h, q0["id"], "A").status_code == 200
    r = answer(c, sid, h, q0["id"], "B")
    assert r.status_code == 409 and "'A'" in r.json()["detail"]
    assert _counts(tmp_path)["responses"] == 1


def test_concurrent_different_answers_one_wins(c, tmp_path):
    sid, h, _ = new_session(c)
    q0 = current_query(c, sid, h)
    codes: dict[str, int] = {}
    threads = [threading.Thread(target=lambda ch=ch: codes.__setitem__(ch, answer(c, sid, h, q0["id"], ch).status_code))
               for ch in ("A", "B")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(codes.values()) == [200, 409]
    assert _counts(tmp_path)["responses"] == 1


def test_answering_a_query_of_an_automated_session_is_409(c):
    sid, h, _ = new_session(c, expert="automated", max_queries=2)
    data = finished(c, sid, h)
    assert data["status"] == "finished"
    export = c.get(f"{API}/{sid}/export", headers=h).json()
    last = export["queries"][-1]
    other = "B" if last["answer"]["choice"] != "B" else "A"
    assert answer(c, sid, h, last["id"], other).status_code == 409


def test_query_after_the_end_is_409(c):
    sid, h, _ = new_session(c, max_queries=1)
    q0 = current_query(c, sid, h)
    assert answer(c, sid, h, q0["id"], "A").status_code == 200
    assert finished(c, sid, h)["status"] == "finished"
    r = c.get(f"{API}/{sid}/query", headers=h)
    assert r.status_code == 409 and "finished" in r.json()["detail"]


def test_equal_and_skip_are_accepted_and_the_session_goes_on(c):
    sid, h, _ = new_session(c, max_queries=3)
    for choice in ("equal", "skip", "A"):
        q = current_query(c, sid, h)
        assert answer(c, sid, h, q["id"], choice).status_code == 200
    assert finished(c, sid, h)["answers"] == 3
    export = c.get(f"{API}/{sid}/export", headers=h).json()
    assert [q["answer"]["choice"] for q in export["queries"]] == ["equal", "skip", "A"]


def test_unknown_session_is_404(c):
    _, h, _ = new_session(c)
    assert c.get(f"{API}/0123456789abcdef", headers=h).status_code == 404
    assert c.get(f"{API}/nope/query", headers=h).status_code == 404


def test_unknown_or_foreign_query_is_404(c):
    sid, h, _ = new_session(c)
    sid2, h2, _ = new_session(c)
    q = current_query(c, sid, h)
    assert answer(c, sid, h, 10**6, "A").status_code == 404
    assert answer(c, sid2, h2, q["id"], "A").status_code == 404  # belongs to the other session


def test_missing_token_is_401(c):
    sid, _, _ = new_session(c)
    r = c.get(f"{API}/{sid}")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    assert c.get(f"{API}/{sid}", headers={"Authorization": "Basic eDp5"}).status_code == 401


def test_wrong_token_is_403(c):
    sid, _, _ = new_session(c)
    _, h2, _ = new_session(c)
    for url in ("", "/query", "/policy", "/export"):
        assert c.get(f"{API}/{sid}{url}", headers=h2).status_code == 403
    assert c.post(f"{API}/{sid}/queries/1/answer", headers=h2,
                  json={"choice": "A", "response_ms": 1}).status_code == 403


def test_bicycle_defaults_fit_the_step_budget_to_173_queries():
    """The SMC resample counts a fresh rollout step as FRESH_ROLLOUT_STEP_WORK policy
    evaluations, so Bicycle's defaults fit a 150-query curve but not 200 queries."""
    from pydantic import ValidationError

    from app.sessions.schemas import SessionCreate

    SessionCreate(domain="bicycle", selector="ebc", max_queries=173)
    with pytest.raises(ValidationError, match="one resample 5.0.e\\+10 policy evaluations"):
        SessionCreate(domain="bicycle", selector="ebc", max_queries=174)


@pytest.mark.parametrize(
    ("body", "needle"),
    [
        ({"domain": "moon_car"}, "moon_car"),
        ({"selector": "best"}, "best"),
        ({"expert": "oracle"}, "human"),
        ({"seed": "3"}, "integer"),
        ({"seed": -1}, "greater than or equal"),
        ({"max_queries": 0}, "greater than or equal"),
        ({"settings": {"n_chain": 2}}, "n_chain"),
        ({"settings": {"n_chains": 0}}, "n_chains"),
        ({"settings": {"sigma_r": float("inf")}}, "finite"),
        # each count is allowed, but together they would not fit in memory
        ({"settings": TINY | {"smc": False, "n_chains": 64, "n_references": 64,
                              "n_rollouts_per_reference": 64}}, "the sampler's kernel"),
        # every setting has a range a person would need (without one, these stall the learner)
        ({"settings": TINY | {"n_leapfrog": 1_000_000}}, "'n_leapfrog' must lie in [1, 100]"),
        ({"settings": TINY | {"n_warmup_first": 1_000_000}},
         "'n_warmup_first' must lie in [1, 1000]"),
        ({"settings": TINY | {"expert_rollouts": 1_000_000}, "domain": "bicycle"},
         "'expert_rollouts' must lie in [1, 4096]"),
        # two particles passed and then crashed the first move (it needs two others)
        ({"settings": TINY | {"n_particles": 2}}, "'n_particles' must lie in [3, 1024]"),
        # each within its range, but together more work per step than one session may ask for
        ({"settings": {"smc": False, "n_chains": 64, "n_leapfrog": 100, "n_references": 16}},
         "one resample 5.3e+10 policy evaluations, more than the 5e+10"),
        ({"settings": {"smc": False, "n_leapfrog": 100}, "domain": "bicycle",
          "max_queries": 100}, "lower n_leapfrog=100 or max_queries=100"),
        ({"settings": {"n_particles": 1024, "smc_moves": 20}, "domain": "bicycle",
          "max_queries": 100}, "lower n_particles=1024, smc_moves=20 or max_queries=100"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_bad_session_bodies_are_422_naming_the_problem(c, tmp_path, body, needle):
    payload = {"domain": "mountain_car", "selector": "qbd", "seed": 1, "settings": TINY} | body
    r = c.post(API, json=payload) if "inf" not in str(body) else c.post(
        API, content='{"domain": "mountain_car", "settings": {"sigma_r": Infinity}}',
        headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert needle in str(r.json()["detail"])
    assert _counts(tmp_path)["sessions"] == 0


@pytest.mark.parametrize(
    "content",
    [
        '{"choice": "A", "response_ms": 5',  # malformed JSON
        '{"choice": "maybe", "response_ms": 5}',  # unknown choice
        '{"choice": "A", "response_ms": NaN}',  # NaN
        '{"choice": "A", "response_ms": 1.5}',  # wrong type
        '{"choice": "A", "response_ms": "5"}',  # wrong type
        '{"choice": "A"}',  # missing field
        '["A", 5]',  # not an object
    ],
)
def test_bad_answers_are_422_and_store_nothing(c, tmp_path, content):
    sid, h, _ = new_session(c)
    q = current_query(c, sid, h)
    r = c.post(f"{API}/{sid}/queries/{q['id']}/answer", content=content,
               headers=h | {"Content-Type": "application/json"})
    assert r.status_code == 422 and r.json()["detail"][0]["msg"]
    assert _counts(tmp_path)["responses"] == 0
    assert c.get(f"{API}/{sid}", headers=h).json()["current_query_id"] == q["id"]


def test_policy_reports_the_map_theta_and_its_return(c):
    sid, h, _ = new_session(c, max_queries=2)
    for choice in ("A", "B"):
        assert answer(c, sid, h, current_query(c, sid, h)["id"], choice).status_code == 200
    finished(c, sid, h)
    p = poll(c, f"{API}/{sid}/policy", h, lambda r: r.json().get("estimated_return") is not None).json()
    d = get_domain("mountain_car")
    assert p["n_answers"] == 2 and np.asarray(p["theta"]).shape == d.theta_shape
    assert p["action_names"] == list(d.action_names) and p["eval_episodes"] == TINY["eval_episodes"]
    assert -d.T <= p["estimated_return"] <= 0  # mountain car: -1 per step until the goal
    assert p["diagnostics"]["n_answers"] == 2 and 0 <= p["diagnostics"]["acceptance"] <= 1
    # the plot's scale: tpq experiment's reference returns for seed 0, once the evaluator has them
    p = poll(c, f"{API}/{sid}/policy", h, lambda r: r.json()["reference_returns"] is not None).json()
    assert p["reference_returns"] == reference_returns("mountain_car", 0)
    assert p["reference_returns"]["target"] > -200 and p["reference_returns"]["uniform"] == -500


def test_an_inferred_response_noise_is_reported_by_the_policy_and_the_export(c, tmp_path):
    """``noise_log_sd`` > 0: GET /policy and every snapshot of the export carry the noise the
    learner infers (median within its 10-90 % band); with it fixed, they carry none. A bad
    value, or one the HMC engine cannot use, is a 422 that names it and stores nothing."""
    sid, h, _ = new_session(c, max_queries=2, settings=TINY | {"noise_log_sd": 0.8},
                            expert="automated", expert_noise="probit:3")
    finished(c, sid, h)
    p = c.get(f"{API}/{sid}/policy", headers=h).json()
    noise = p["diagnostics"]["noise"]
    assert 0 < noise["q10"] <= noise["median"] <= noise["q90"]
    e = c.get(f"{API}/{sid}/export?posterior=true", headers=h).json()
    assert e["snapshots"][-1]["noise"] == noise
    assert len(e["snapshots"][-1]["posterior"]["noise"]) == TINY["n_particles"]
    assert e["session"]["expert_noise"] == "probit:3"
    fixed, h2, _ = new_session(c, max_queries=1)
    answer(c, fixed, h2, current_query(c, fixed, h2)["id"], "A")
    finished(c, fixed, h2)
    assert c.get(f"{API}/{fixed}/policy", headers=h2).json()["diagnostics"]["noise"] is None
    before = _counts(tmp_path)
    for body, message in [({"settings": {"noise_log_sd": 5}}, "noise_log_sd"),
                          ({"settings": {"noise_log_sd": 0.5, "smc": False}}, "needs the SMC engine"),
                          ({"settings": {"surprise_response": True, "smc": False}},
                           "surprise_response"),
                          ({"expert": "automated", "expert_noise": "mistake:2"}, "mistake:2")]:
        r = c.post(API, json={"domain": "mountain_car"} | body)
        assert r.status_code == 422 and message in r.text, r.text
    assert _counts(tmp_path) == before


def test_export_holds_queries_answers_and_snapshots(c):
    sid, h, _ = new_session(c, max_queries=2)
    for choice in ("A", "equal"):
        assert answer(c, sid, h, current_query(c, sid, h)["id"], choice).status_code == 200
    finished(c, sid, h)
    e = c.get(f"{API}/{sid}/export", headers=h).json()
    assert e["session"]["status"] == "finished"
    assert [q["index"] for q in e["queries"]] == [0, 1]
    assert [q["answer"]["choice"] for q in e["queries"]] == ["A", "equal"]
    assert np.asarray(e["queries"][0]["thetas"]).shape == (2, *get_domain("mountain_car").theta_shape)
    assert [s["n_answers"] for s in e["snapshots"]] == [0, 1, 2]
    assert all(s["posterior"] is None for s in e["snapshots"])
    full = c.get(f"{API}/{sid}/export?posterior=true", headers=h).json()
    # Mountain Car's default engine is SMC: the posterior is the particles
    post = full["snapshots"][2]["posterior"]
    assert np.asarray(post["samples"]).shape[0] == TINY["n_particles"]


def test_automated_session_runs_to_completion_on_the_server(c):
    sid, h, _ = new_session(c, expert="automated", max_queries=3, selector="ebc")
    data = finished(c, sid, h)
    assert data["status"] == "finished" and data["answers"] == 3 and data["current_query_id"] is None


def test_openapi_docs_are_served(c):
    assert c.get("/docs").status_code == 200
    paths = c.get("/openapi.json").json()["paths"]
    assert "/api/v1/sessions/{session_id}/queries/{query_id}/answer" in paths


def test_query_long_poll_answers_when_the_query_is_stored(tmp_path, monkeypatch):
    import time

    import app.learner.compute

    real = app.learner.compute.step
    monkeypatch.setattr(app.learner.compute, "step", lambda *a: (time.sleep(1.0), real(*a))[1])
    with client(tmp_path) as c:
        sid, h, _ = new_session(c)
        t0 = time.monotonic()
        r = c.get(f"{API}/{sid}/query?wait=0.2", headers=h)  # still sampling after 0.2 s
        assert r.status_code == 202 and time.monotonic() - t0 >= 0.2
        r = c.get(f"{API}/{sid}/query?wait=30", headers=h)  # held until it is stored
        assert r.status_code == 200 and r.json()["index"] == 0
        assert time.monotonic() - t0 < 30
        for bad in ("-1", "61", "soon"):
            assert c.get(f"{API}/{sid}/query?wait={bad}", headers=h).status_code == 422
        c.delete(f"{API}/{sid}", headers=h)
        assert c.get(f"{API}/{sid}/query?wait=1", headers=h).status_code == 404


def test_query_long_poll_of_a_finished_session_is_409(c):
    sid, h, _ = new_session(c, max_queries=1)
    q = current_query(c, sid, h)
    answer(c, sid, h, q["id"], "A")
    r = c.get(f"{API}/{sid}/query?wait=30", headers=h)
    assert r.status_code == 409 and "finished" in r.json()["detail"]

"""The outcome model through the REST API, on both databases: a person's session whose learner
keeps both models of a person replays bit for bit from its answers, ``GET /policy`` says how
the person judges, and a study's results give each participant's probability."""

from __future__ import annotations

import pytest

from tests.sessions_support import TINY, client, current_query, new_session, poll, replay_export

MIXTURE = TINY | {"outcome_prior": 0.5, "outcome_particles": 64, "plan_iterations": 1,
                  "plan_draws": 2, "plan_candidates": 4, "plan_episodes": 1, "plan_horizon": 50}
ADMIN = "outcome-admin-token-0123456789abcdef"


@pytest.mark.parametrize("ahead_prior", [0.0, 0.5])
def test_a_session_with_both_models_says_how_the_person_judges_and_replays(tmp_path,
                                                                           ahead_prior):
    settings = MIXTURE | ({"outcome_ahead_prior": ahead_prior, "ahead_rollouts": 2}
                          if ahead_prior else {})
    with client(tmp_path) as c:
        sid, headers, body = new_session(c, selector="ebc", settings=settings, max_queries=3)
        assert body["settings"]["outcome_prior"] == 0.5
        for choice in ("A", "B", "equal"):
            q = current_query(c, sid, headers)
            r = c.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=headers,
                       json={"choice": choice, "response_ms": 300})
            assert r.status_code == 200, r.text
        policy = poll(c, f"/api/v1/sessions/{sid}/policy", headers,
                      lambda r: r.status_code == 200 and r.json()["n_answers"] == 3).json()
        judge = policy["judge"]
        assert 0.0 <= judge["outcome_probability"] <= 1.0
        assert judge["reported"] == ("outcome" if judge["outcome_probability"] > 0.5 else "target")
        if ahead_prior:
            assert 0.0 <= judge["looks_ahead"] <= 1.0
        else:
            assert judge["looks_ahead"] is None
        assert list(judge["reward"]) == ["position", "height", "speed", "position_sq",
                                         "speed_sq", "absorbed"]
        export = c.get(f"/api/v1/sessions/{sid}/export?posterior=true", headers=headers).json()
        assert export["snapshots"][0]["outcome_probability"] == pytest.approx(0.5)
        assert export["snapshots"][-1]["outcome_probability"] == pytest.approx(
            judge["outcome_probability"])
    replay_export(export)  # both models' posteriors, as the answers make them, bit for bit


def test_the_papers_learner_has_no_judge(tmp_path):
    with client(tmp_path) as c:
        sid, headers, _ = new_session(c, max_queries=1)
        q = current_query(c, sid, headers)
        c.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=headers,
               json={"choice": "A", "response_ms": 300})
        policy = poll(c, f"/api/v1/sessions/{sid}/policy", headers,
                      lambda r: r.status_code == 200 and r.json()["n_answers"] == 1).json()
        assert policy["judge"] is None


def test_a_study_gives_each_participant_the_probability_they_judge_by_outcomes(tmp_path):
    admin = {"Authorization": f"Bearer {ADMIN}"}
    with client(tmp_path, admin_token=ADMIN) as c:
        r = c.post("/api/v1/studies", headers=admin, json={
            "name": "who judges how", "domain": "mountain_car", "max_queries": 2,
            "participants_per_condition": 1, "practice_queries": 0, "check_rate": 0,
            "conditions": [{"selector": "ebc", "settings": MIXTURE},
                           {"selector": "ebc", "settings": TINY}]})
        assert r.status_code == 201, r.text
        study = r.json()["id"]
        for pid in ("p1", "p2"):
            c.cookies.clear()
            r = c.get(f"/studies/{study}/join?pid={pid}", follow_redirects=False)
            where = r.headers["location"]
            me, token = where.split("/")[2].split("#")[0], where.split("token=")[1]
            h = {"Authorization": f"Bearer {token}"}
            assert c.post(f"/api/v1/participants/{me}/begin", headers=h).status_code == 200
            for _ in range(2):
                step = poll(c, f"/api/v1/participants/{me}/step?wait=5", h,
                            lambda r: r.status_code == 200).json()
                assert c.post(f"/api/v1/participants/{me}/answer", headers=h, json={
                    "step": step["step"], "choice": "A", "response_ms": 200}).status_code == 200

        def judged(r):
            ps = r.json()["participants"]
            return r.status_code == 200 and any(p["outcome_probability"] is not None for p in ps)

        people = poll(c, f"/api/v1/studies/{study}/results", admin, judged).json()["participants"]
        by_condition = {p["condition"]: p["outcome_probability"] for p in people}
        assert 0.0 <= by_condition[0] <= 1.0
        assert by_condition[1] is None

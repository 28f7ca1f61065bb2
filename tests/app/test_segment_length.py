"""A session's query length K through the API, the CLI and studies: a session with
``settings.segment_length`` poses queries whose runs have that many steps (a built-in domain
and Gymnasium's CartPole-v1), the automated expert answers them, a query's replay plays K + 1
poses per run, the session's view, its policy file and ``GET /domains`` say which K, a study
condition's K reaches its participants' sessions, trials and replays, and a K the domain does
not allow is refused (422 over REST, exit 2 from the CLI) without storing anything."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import zstandard
from msgspec import msgpack
from sqlalchemy import select
from sqlalchemy.orm import Session

from app.cli import main as tpq
from app.domains import get_domain
from app.replay.record import HOLD_SECONDS
from app.studies.plan import shared_segment_length
from app.studies.simulate import simulate_participant
from db.engine import make_engine
from db.models import QueryRow, StudyRow
from tests.sessions_support import TINY, client, db_url, finished, poll, replay_export

ADMIN = "segment-length-admin-token-0123456789"
H = {"Authorization": f"Bearer {ADMIN}"}
API = "/api/v1/sessions"


def _poses(data: bytes, name: str) -> list[tuple[float, list[float]]]:
    """The (time, position) messages of scene node ``name`` in a ``.viser`` recording."""
    inner = zstandard.ZstdDecompressor().decompress(
        data[8:], max_output_size=int.from_bytes(data[:8], "little"))
    n = int.from_bytes(inner[:8], "little")
    rec = msgpack.decode(inner[8:8 + n])
    return [(t, m["position"]) for t, m in rec["messages"]
            if m["type"] == "SetPositionMessage" and m["name"] == name], rec["durationSeconds"]


def _automated(c, domain: str, selector: str, k: int | None, queries: int = 3,
               settings: dict | None = None) -> tuple[str, dict[str, str], dict]:
    extra = {} if k is None else {"segment_length": k}
    r = c.post(API, json={"domain": domain, "selector": selector, "expert": "automated",
                          "seed": 5, "max_queries": queries,
                          "settings": (TINY if settings is None else settings) | extra})
    assert r.status_code == 201, r.text
    sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
    assert finished(c, sid, h)["status"] == "finished"
    poll(c, f"{API}/{sid}/export", h, lambda r: len(r.json()["snapshots"]) == queries + 1)
    return sid, h, c.get(f"{API}/{sid}/export?posterior=true", headers=h).json()


def test_a_session_of_four_step_queries_is_answered_replayed_and_says_its_K(tmp_path: Path):
    with client(tmp_path) as c:
        sid, h, export = _automated(c, "mountain_car", "qbd", 4)
        view = c.get(f"{API}/{sid}", headers=h).json()
        assert view["segment_length"] == 4 and view["settings"]["segment_length"] == 4
        qs = export["queries"]
        assert len(qs) == 3 and all(q["answer"]["choice"] in ("A", "B", "equal") for q in qs)
        for q in qs:
            for t in q["trajectories"]:
                assert (len(t["states"]), len(t["actions"])) == (5, 4)
        replay_export(export)  # every posterior and query again from the answers, at K = 4
        # the replay of a query: K + 1 poses of each car, (K + 1) dt seconds and the hold
        data = c.get(f"{API}/{sid}/queries/{qs[0]['id']}/replay.viser", headers=h).content
        moves, seconds = _poses(data, "/p0/car")
        dt = get_domain("mountain_car").dt
        assert len(moves) == 5 and len(_poses(data, "/p1/car")[0]) == 5
        assert seconds == pytest.approx(5 * dt + HOLD_SECONDS)
        cars = np.array([p for _, p in moves])
        assert np.ptp(cars[:, 0]) > 0  # the car moves along its four steps
        # the policy file says which K its answers were given at
        policy = c.get(f"{API}/{sid}/policy/file", headers=h).json()
        assert policy["provenance"]["segment_length"] == 4
        # a session with the default shows the domain's own K
        r = c.post(API, json={"domain": "mountain_car", "selector": "random", "seed": 1,
                              "max_queries": 2, "settings": TINY})
        assert r.json()["segment_length"] == 10 and r.json()["settings"]["segment_length"] == 0
        assert r.json()["segment_length"] == get_domain("mountain_car").K


@pytest.mark.slow
def test_a_cartpole_v1_session_of_twelve_step_queries(tmp_path: Path):
    pytest.importorskip("gymnasium")
    with client(tmp_path) as c:
        sid, h, export = _automated(c, "gymnasium:CartPole-v1", "random", 12, queries=3)
        assert c.get(f"{API}/{sid}", headers=h).json()["segment_length"] == 12
        S = get_domain("gymnasium:CartPole-v1").state_dim
        for q in export["queries"]:
            assert q["answer"]["choice"] in ("A", "B", "equal")
            for t in q["trajectories"]:
                assert np.asarray(t["states"]).shape == (13, S) and len(t["actions"]) == 12
        replay_export(export)
        listed = c.get("/api/v1/domains/gymnasium:CartPole-v1").json()
        assert (listed["K"], listed["K_range"]) == (50, [1, 500])


def test_a_K_the_domain_does_not_allow_is_refused_and_nothing_is_stored(tmp_path: Path):
    with client(tmp_path, admin_token=ADMIN) as c:
        for domain, k, shown in (("mountain_car", 501, "1..500"), ("bicycle", 1000, "1..999"),
                                 ("cart_pole", 100_001, "[0, 100000]"),
                                 ("cart_pole", -1, "[0, 100000]")):
            r = c.post(API, json={"domain": domain, "selector": "random", "seed": 1,
                                  "settings": {"segment_length": k}})
            assert r.status_code == 422, r.text
            assert str(k) in r.text and shown in r.text and "segment_length" in r.text, r.text
        r = c.post(API, json={"domain": "cart_pole", "selector": "random", "seed": 1,
                              "settings": {"segment_length": 2.5}})
        assert r.status_code == 422 and "segment_length" in r.text
        assert c.get("/api/v1/domains/bicycle").json()["K_range"] == [1, 999]
        assert c.get(API, headers=H).json() == []


def test_the_cli_takes_a_K_and_refuses_one_out_of_range(tmp_path: Path, capsys):
    url = db_url(tmp_path)
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    for command in (["run", "--selector", "qbd", "--queries", "2", "--seed", "1", "--db", url],
                    ["experiment", "--queries", "2", "--runs", "1", "--out",
                     str(tmp_path / "x")],
                    ["calibrate", "--selector", "qbd", "--answers", "2", "--replicates", "1",
                     "--out", str(tmp_path / "y")]):
        with pytest.raises(SystemExit) as exc:
            tpq([command[0], "--domain", "cart_pole", *command[1:], "--set",
                 "segment_length=501"])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and "segment_length 501" in err and "1..500" in err, err
    assert tpq(["run", "--domain", "cart_pole", "--selector", "random", "--queries", "2",
                "--seed", "2", "--db", url, *sets, "--set", "segment_length=6"]) == 0
    out = capsys.readouterr().out
    assert "answers " in out and "seed 2, 6 steps per run)" in out
    engine = make_engine(url)
    with Session(engine) as db:
        rows = db.scalars(select(QueryRow)).all()
        assert len(rows) == 2
        assert {np.asarray(r.states).shape for r in rows} == {(2, 7, 4)}
    engine.dispose()


@pytest.mark.slow
def test_a_study_conditions_K_reaches_its_participants(tmp_path: Path):
    """Two conditions, K = 5 and the domain's own 10: each participant's practice pair,
    checks and queries are of their condition's K; the calibration pairs, which both see, are
    of the domain's K (the conditions differ)."""
    with client(tmp_path, admin_token=ADMIN) as c:
        r = c.post("/api/v1/studies", headers=H, json={
            "name": "k", "domain": "mountain_car", "seed": 3, "max_queries": 2,
            "participants_per_condition": 1, "practice_queries": 1, "check_rate": 0.5,
            "calibration_pairs": 1,
            "conditions": [{"selector": "random", "settings": TINY | {"segment_length": 5}},
                           {"selector": "random", "settings": TINY}]})
        assert r.status_code == 201, r.text
        study = r.json()
        for i in range(2):
            done = simulate_participant(c, study["id"], f"sim-{i}", "noiseless",
                                        np.random.default_rng(i))
            assert done.completion_code
        everything = c.get(f"/api/v1/studies/{study['id']}/export", headers=H).json()
        by_condition = {p["condition"]: p for p in everything["participants"]}
        assert set(by_condition) == {0, 1}
        for condition, k in ((0, 5), (1, 10)):
            p = by_condition[condition]
            session = p["session"]
            assert session["session"]["segment_length"] == k
            assert session["session"]["settings"]["segment_length"] == (5 if k == 5 else 0)
            assert len(session["queries"]) == 2
            assert {len(t["actions"]) for q in session["queries"]
                    for t in q["trajectories"]} == {k}
            kinds = {t["kind"]: len(t["actions"][0]) for t in p["trials"]}
            assert kinds.pop("calibration") == 10  # the pairs both conditions see alike
            assert kinds.pop("practice") == k and kinds and set(kinds.values()) == {k}, kinds
        # a condition's K out of range is refused when the study is made
        r = c.post("/api/v1/studies", headers=H, json={
            "name": "bad", "domain": "mountain_car", "max_queries": 2,
            "participants_per_condition": 1,
            "conditions": [{"selector": "random", "settings": {"segment_length": 600}}]})
        assert r.status_code == 422 and "segment_length 600" in r.text and "1..500" in r.text


def test_calibration_pairs_take_the_conditions_K_where_they_all_share_one():
    def study(*ks):
        return StudyRow(conditions=[{"selector": "random", "settings": {"segment_length": k}}
                                    for k in ks])

    assert shared_segment_length(study(6, 6)) == 6
    assert shared_segment_length(study(6, 0)) == 0
    assert shared_segment_length(StudyRow(conditions=[{"selector": "qbd"}])) == 0

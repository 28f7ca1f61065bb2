"""The learning loop: restarts resume from the database alone, speculation changes nothing, and
the service, ``tpq run`` and a plain :mod:`core.protocol` loop agree for a seed."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from app.cli import main as tpq
from app.domains import get_domain
from core.learner import AutomatedExpert, LearnerConfig, Posterior
from core.protocol import expert_choice, learning_step
from tests.sessions_support import (
    DEADLINE,
    TINY,
    answer,
    client,
    current_query,
    db_url,
    finished,
    new_session,
    replay_export,
)

API = "/api/v1/sessions"


def reference(selector: str, seed: int, choices: list[str] | None, max_queries: int,
              expert: bool = False) -> tuple[list, list[str], list[Posterior]]:
    """A plain loop over :func:`core.protocol.learning_step`: queries, choices, posteriors."""
    domain = get_domain("mountain_car")
    config = LearnerConfig.for_domain(domain, **TINY)
    oracle = AutomatedExpert(domain, config, "probit")
    queries, chosen, posteriors = [], [], []
    posterior, query = learning_step(domain, config, selector, seed, [], [], None, max_queries)
    posteriors.append(posterior)
    while query is not None:
        n = len(chosen)
        chosen.append(expert_choice(oracle, query, seed, n) if expert else choices[n])
        queries.append(query)
        posterior, query = learning_step(domain, config, selector, seed, queries, chosen,
                                         posterior, max_queries)
        posteriors.append(posterior)
    return queries, chosen, posteriors


def export(c, sid, h):
    return c.get(f"{API}/{sid}/export?posterior=true", headers=h).json()


def assert_matches_reference(e: dict, ref: tuple) -> None:
    queries, choices, posteriors = ref
    assert [q["answer"]["choice"] for q in e["queries"]] == choices
    for q, rq in zip(e["queries"], queries, strict=True):
        assert np.array_equal([t["states"] for t in q["trajectories"]], rq.states)
        assert np.array_equal(q["thetas"], rq.thetas)
    for s, rp in zip(e["snapshots"], posteriors, strict=True):
        assert np.array_equal(s["map_theta"], rp.map_theta)
        assert np.array_equal(s["posterior"]["samples"], rp.samples)


@pytest.mark.slow
def test_instant_answers_get_provisional_queries_that_replay_exactly(tmp_path):
    """A person faster than the sampler: each answer comes the moment its query appears, so the
    next query is provisional (chosen from reweighted draws) while the resample runs."""
    # HMC, whose settings these are (the SMC engine's resample with TINY's particles is quick
    # enough that an instant answer often finds it done)
    slow = TINY | dict(smc=False, n_chains=8, n_warmup=60, n_samples=20, n_leapfrog=8,
                       n_references=4, n_rollouts_per_reference=8, n_candidates=8)
    choices = ["A", "B", "B", "A", "skip", "equal"]
    with client(tmp_path, compute_workers=2) as c:
        sid, h, _ = new_session(c, selector="ebc", seed=3, max_queries=len(choices), settings=slow)
        for choice in choices:
            q = current_query(c, sid, h)
            assert answer(c, sid, h, q["id"], choice).status_code == 200
        assert finished(c, sid, h)["answers"] == len(choices)
        e = export(c, sid, h)
    assert [q["answer"]["choice"] for q in e["queries"]] == choices
    assert replay_export(e) >= 2


@pytest.mark.slow
@pytest.mark.parametrize("workers", [0, 2], ids=["in-thread", "processes"])
def test_speculated_answers_give_exactly_the_computed_next_query(tmp_path, workers):
    choices = ["A", "B", "A"]
    with client(tmp_path, compute_workers=workers) as c:
        service = c.app.state.service
        sid, h, _ = new_session(c, selector="qbd", seed=5, max_queries=3)
        for n, choice in enumerate(choices):
            q = current_query(c, sid, h)
            deadline = time.monotonic() + DEADLINE  # let both speculations finish first
            while service.speculated(sid) != {(n + 1, "A"), (n + 1, "B")}:
                assert time.monotonic() < deadline
                time.sleep(0.01)
            assert answer(c, sid, h, q["id"], choice).status_code == 200
        finished(c, sid, h)
        e = export(c, sid, h)
    assert_matches_reference(e, reference("qbd", 5, choices, 3))
    assert replay_export(e) == 0


def test_restart_resumes_each_pending_step_exactly(tmp_path):
    choices = ["B", "equal", "A"]
    with client(tmp_path, run_worker=False) as c:  # created, then the server "dies"
        sid, h, _ = new_session(c, selector="ebc", seed=9, max_queries=3)
    with client(tmp_path) as c:  # resumes: prior and query 0
        q0 = current_query(c, sid, h)
    with client(tmp_path, run_worker=False) as c:  # answered, then down before the resample
        assert answer(c, sid, h, q0["id"], choices[0]).status_code == 200
        assert c.get(f"{API}/{sid}/query", headers=h).status_code == 202
    with client(tmp_path) as c:  # resumes with posterior 1 and query 1
        for choice in choices[1:]:
            assert answer(c, sid, h, current_query(c, sid, h)["id"], choice).status_code == 200
        assert finished(c, sid, h)["answers"] == 3
        e = export(c, sid, h)
    assert_matches_reference(e, reference("ebc", 9, choices, 3))


def test_automated_session_resumes_after_restart_and_matches_the_reference(tmp_path):
    with client(tmp_path, run_worker=False) as c:
        sid, h, _ = new_session(c, expert="automated", selector="qbd", seed=21, max_queries=4)
    with client(tmp_path) as c:
        assert finished(c, sid, h)["status"] == "finished"
        e = export(c, sid, h)
    assert_matches_reference(e, reference("qbd", 21, None, 4, expert=True))


def test_tpq_run_matches_the_reference_loop(tmp_path, capsys):
    url = db_url(tmp_path)
    sets = [a for k, v in TINY.items() for a in ("--set", f"{k}={v}")]
    argv = ["run", "--domain", "mountain_car", "--selector", "qbd", "--queries", "3",
            "--seed", "4", "--db", url, *sets]
    assert tpq(argv) == 0
    out = capsys.readouterr().out
    _, choices, posteriors = reference("qbd", 4, None, 3, expert=True)
    assert f"answers {''.join(c[0] for c in choices)}" in out
    assert out.count("MAP return") == 4
    printed = out.split("MAP theta ")[1].strip()
    assert np.array_equal(json.loads(printed), posteriors[-1].map_theta)


def test_tpq_run_refuses_bad_values(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        tpq(["run", "--domain", "mountain_car", "--selector", "qbd", "--queries", "0", "--seed",
             "1", "--db", db_url(tmp_path)])
    assert exc.value.code == 2 and "max_queries" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        tpq(["run", "--domain", "mountain_car", "--selector", "qbd", "--queries", "2", "--seed",
             "1", "--db", db_url(tmp_path), "--set", "n_chain=3"])
    assert exc.value.code == 2 and "n_chain" in capsys.readouterr().err


@pytest.mark.parametrize(("args", "needle"), [(["--db", "nonsense://x"], "nonsense"),
                                              (["--port", "70000"], "70000"),
                                              (["--workers", "-1"], "-1")])
def test_tpq_serve_refuses_bad_values(capsys, args, needle):
    with pytest.raises(SystemExit) as exc:
        tpq(["serve", *args])
    assert exc.value.code == 2 and needle in capsys.readouterr().err


def test_settings_come_from_the_environment(tmp_path, monkeypatch):
    from app.settings import Settings

    monkeypatch.setenv("TPQ_DATA_DIR", str(tmp_path / "d"))
    monkeypatch.delenv("TPQ_DATABASE_URL", raising=False)
    assert Settings.from_env().database_url == f"sqlite:///{tmp_path / 'd' / 'tpq.sqlite3'}"
    monkeypatch.setenv("TPQ_DATABASE_URL", "sqlite:///elsewhere.db")
    assert Settings.from_env().database_url == "sqlite:///elsewhere.db"
    assert Settings.from_env(database_url="sqlite:///given.db").database_url == "sqlite:///given.db"

"""Shared pieces of the storage/API/service tests: tiny learner settings, an app on a real
SQLite file, polling helpers (no sleeps asserted on: deadlines only guard against hangs), and
the check that an exported session replays bit for bit from its answers."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from fastapi.testclient import TestClient

from app.domains import get_domain
from app.main import create_app
from app.settings import Settings
from core.learner import LearnerConfig, Posterior, Query
from core.protocol import learning_step, provisional_query

#: learner settings small enough that a step takes milliseconds
TINY: dict[str, Any] = dict(
    n_chains=2, n_warmup=2, n_samples=3, n_warmup_first=3, n_leapfrog=2, n_references=2,
    n_rollouts_per_reference=2, n_candidates=3, qbd_rollouts=2, ebc_samples=3, ebc_rollouts=2,
    expert_rollouts=4, eval_episodes=2,
    n_particles=4, smc_moves=1, mode_candidates=6, mode_elites=3, mode_iterations=1,
)
DEADLINE = 60.0


#: tmp_path -> the database URL of a test that runs on PostgreSQL (``tests/backends.py``)
BACKEND_URLS: dict[Path, str] = {}


def db_url(tmp_path: Path) -> str:
    """The test's database: a SQLite file in ``tmp_path``, or its PostgreSQL database."""
    return BACKEND_URLS.get(Path(tmp_path), f"sqlite:///{tmp_path / 'tpq.sqlite3'}")


@contextlib.contextmanager
def client(tmp_path: Path, **flags: Any) -> Iterator[TestClient]:
    """The real app (lifespan included) over ``tmp_path/tpq.sqlite3``."""
    app = create_app(Settings(data_dir=tmp_path, database_url=db_url(tmp_path), **flags))
    with TestClient(app) as c:
        yield c


def new_session(c: TestClient, **body: Any) -> tuple[str, dict[str, str], dict[str, Any]]:
    """POST a session (mountain car, QBD, tiny settings unless overridden) -> id, headers, body."""
    payload = {"domain": "mountain_car", "selector": "qbd", "expert": "human", "seed": 11,
               "max_queries": 3, "settings": TINY} | body
    r = c.post("/api/v1/sessions", json=payload)
    assert r.status_code == 201, r.text
    data = r.json()
    return data["id"], {"Authorization": f"Bearer {data['token']}"}, data


def poll(c: TestClient, url: str, headers: dict[str, str], until: Any) -> Any:
    """GET ``url`` until ``until(response)`` holds; returns that response."""
    deadline = time.monotonic() + DEADLINE
    while True:
        r = c.get(url, headers=headers)
        if until(r):
            return r
        assert time.monotonic() < deadline, f"{url} never got there: {r.status_code} {r.text[:200]}"
        time.sleep(0.01)


def current_query(c: TestClient, sid: str, headers: dict[str, str]) -> dict[str, Any]:
    r = poll(c, f"/api/v1/sessions/{sid}/query", headers, lambda r: r.status_code != 202)
    assert r.status_code == 200, r.text
    return r.json()


def answer(c: TestClient, sid: str, headers: dict[str, str], query_id: int, choice: str,
           response_ms: int = 1234) -> Any:
    return c.post(f"/api/v1/sessions/{sid}/queries/{query_id}/answer", headers=headers,
                  json={"choice": choice, "response_ms": response_ms})


def finished(c: TestClient, sid: str, headers: dict[str, str]) -> dict[str, Any]:
    r = poll(c, f"/api/v1/sessions/{sid}", headers, lambda r: r.json()["status"] != "active")
    return r.json()


def replay_export(e: dict[str, Any]) -> int:
    """Recompute every stored posterior and query of an exported session (``?posterior=true``)
    from its answers alone, and check that each is bit-identical; returns how many queries were
    provisional.

    Posterior k: :func:`learning_step` warm-started from the snapshot its diagnostics name. Query
    n: the query of posterior n's step, or for a provisional one :func:`provisional_query` from
    the posterior it names, reweighted by the answers since.
    """
    s = e["session"]
    config = LearnerConfig.from_dict(s["settings"])
    domain = config.domain_view(get_domain(s["domain"]))  # the session's K
    queries = [Query.from_dict({
        "start": q["start_state"], "states": [t["states"] for t in q["trajectories"]],
        "actions": [t["actions"] for t in q["trajectories"]], "thetas": q["thetas"],
    }) for q in e["queries"]]
    choices = [q["answer"]["choice"] for q in e["queries"] if q["answer"] is not None]
    posteriors = {p["n_answers"]: Posterior.from_dict(p["posterior"]) for p in e["snapshots"]}
    assert set(posteriors) >= {0, len(choices)}  # the prior and the posterior after every answer
    args = (domain, config, s["selector"], s["seed"])
    for k, post in posteriors.items():
        previous = posteriors[post.based_on] if k else None
        ref, ref_query = learning_step(*args, queries[:k], choices[:k], previous, s["max_queries"])
        assert np.array_equal(post.samples, ref.samples)
        if ref.outcome is not None:  # both models of a person (core.mixture): the reward's too
            assert np.array_equal(post.outcome.weights, ref.outcome.weights)
            assert np.array_equal(post.outcome.policy, ref.outcome.policy)
            assert post.outcome_log_odds == ref.outcome_log_odds
        if k < len(queries) and e["queries"][k]["provisional"] is None:
            assert np.array_equal(queries[k].states, ref_query.states)
    for n, q in enumerate(e["queries"]):
        if q["provisional"] is None:
            assert n in posteriors
            continue
        m = q["provisional"]["base_answers"]
        assert m < n
        reweighted, ref_query, _ = provisional_query(*args, posteriors[m], queries[m:n],
                                                     choices[m:n])
        assert q["provisional"]["weight_ess"] == reweighted.diagnostics["weight_ess"]
        assert np.array_equal(queries[n].states, ref_query.states)
        assert np.array_equal(queries[n].thetas, ref_query.thetas)
    return sum(q["provisional"] is not None for q in e["queries"])

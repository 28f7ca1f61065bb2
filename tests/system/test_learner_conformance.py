"""The learner's conformance suite: the same scenarios, as a person or the automated expert
would live them through the REST API, against both backends of :class:`app.learner.base.Learner`:

- ``embedded``: ``tpq serve`` with its learner in-process, on its default SQLite file;
- ``jobs``: ``tpq serve --no-workers`` and a ``tpq worker`` process on a real PostgreSQL server.

Both carry out :func:`app.learner.decide.next_actions` through one interpreter, so each scenario
must end the same way on both: the same queries for the same answers, bit for bit; provisional
queries when a person is faster than the resample; the same message when a resample keeps
raising, and the same recovery when it raises once or its owner retries. Faults are injected
into the real processes by ``tests/faults/sitecustomize.py``.
"""

from __future__ import annotations

import os
import subprocess
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from app import jobs
from app.learner.decide import MAX_WORKER_LOSSES, WORKER_DIED
from tests.server_support import Server, long_poll_query, start_worker, stop_processes
from tests.sessions_support import TINY, replay_export

DEADLINE = 120.0
BACKENDS = ["embedded", "jobs"]
FAULTS = Path(__file__).resolve().parents[1] / "faults"
#: how much longer every resample after an answer takes in the slow scenario (a Bicycle step
#: takes about this long); slept, so the scenario costs its neighbours no CPU
SLOW_S = 2.5


class Deployment:
    """A running backend: its API's client, and the log files of its processes."""

    def __init__(self, client: httpx.Client, logs: list[Path]) -> None:
        self.client, self.logs = client, logs

    def log(self) -> str:
        return "\n".join(p.read_text(errors="replace") for p in self.logs if p.exists())


@contextmanager
def deploy(kind: str, tmp_path: Path, request: pytest.FixtureRequest,
           env: dict[str, str] | None = None, *worker_args: str) -> Iterator[Deployment]:
    """Start backend ``kind`` (with ``env`` added to its processes' environment). The job
    backend's worker is started again whenever it exits, as a service manager would."""
    env = (env or {}) | {"PYTHONPATH": os.pathsep.join(
        [str(FAULTS), *filter(None, [os.environ.get("PYTHONPATH")])])}
    tmp_path.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen[bytes]] = []
    servers: list[Server] = []
    stop = threading.Event()
    try:
        if kind == "embedded":
            # one compute process, as a worker has: the learner thread itself stays free
            server = Server(tmp_path / "tpq.sqlite3", tmp_path / "server.log", workers=1,
                            env=env)
        else:
            url = request.getfixturevalue("postgres").new_database()
            jobs.prepare_database(url)
            procs.append(start_worker(url, tmp_path / "worker.log", 3.0, *worker_args, env=env))

            def supervise() -> None:
                while not stop.wait(0.2):
                    if procs[-1].poll() is not None:
                        log = tmp_path / f"worker-{len(procs)}.log"
                        procs.append(start_worker(url, log, 3.0, *worker_args, env=env))

            threading.Thread(target=supervise, daemon=True).start()
            server = Server(tmp_path / "unused.sqlite3", tmp_path / "server.log", database=url,
                            args=("--no-workers",), env=env)
        servers.append(server)
        server.start()
        with httpx.Client(base_url=server.url, timeout=30) as c:
            yield Deployment(c, [tmp_path / "server.log", *sorted(tmp_path.glob("worker*.log"))])
    finally:
        stop.set()
        for s in servers:
            s.stop()
        stop_processes(procs)


def _new(c: httpx.Client, **kw: Any) -> tuple[str, dict[str, str]]:
    body = {"domain": "mountain_car", "selector": "ebc", "expert": "human", "seed": 5,
            "max_queries": 4, "settings": TINY} | kw
    r = c.post("/api/v1/sessions", json=body)
    assert r.status_code == 201, r.text
    return r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}


def _until(c: httpx.Client, path: str, h: dict[str, str], ok: Any) -> dict[str, Any]:
    deadline = time.monotonic() + DEADLINE
    while True:
        r = c.get(path, headers=h)
        if r.status_code == 200 and ok(r.json()):
            return r.json()
        assert time.monotonic() < deadline, f"{path}: {r.status_code} {r.text[:300]}"
        time.sleep(0.05)


def _query(c: httpx.Client, sid: str, h: dict[str, str]) -> dict[str, Any]:
    return long_poll_query(c, sid, h, DEADLINE)


def _answer(c: httpx.Client, sid: str, h: dict[str, str], q: dict[str, Any],
            choice: str) -> None:
    r = c.post(f"/api/v1/sessions/{sid}/queries/{q['id']}/answer", headers=h,
               json={"choice": choice, "response_ms": 600})
    assert r.status_code == 200, r.text


def _status(c: httpx.Client, sid: str, h: dict[str, str], until: Any) -> dict[str, Any]:
    return _until(c, f"/api/v1/sessions/{sid}", h, until)


def _export(c: httpx.Client, sid: str, h: dict[str, str]) -> dict[str, Any]:
    r = c.get(f"/api/v1/sessions/{sid}/export", headers=h, params={"posterior": "true"})
    assert r.status_code == 200, r.text
    return r.json()


# ---- the scenarios -------------------------------------------------------------------------


def prepared_answers(d: Deployment) -> dict[str, Any]:
    """A person who answers once both answers are prepared: each next query is the prepared
    branch of the answer, none provisional."""
    c = d.client
    sid, h = _new(c)
    for n, choice in enumerate("ABBA"):
        q = _query(c, sid, h)
        assert q["index"] == n
        if n < 3:  # the last answer ends the session: no query in its branch
            branches = _until(c, f"/api/v1/sessions/{sid}/queries/{q['id']}/branches", h,
                              lambda b: all(b.get(c) for c in "AB"))
        _answer(c, sid, h, q, choice)
        if n < 3:
            assert _query(c, sid, h)["digest"] == branches[choice]["digest"]
    assert _status(c, sid, h, lambda s: s["status"] != "active")["status"] == "finished"
    export = _export(c, sid, h)
    assert replay_export(export) == 0
    return export


def faster_than_the_resample(d: Deployment) -> dict[str, Any]:
    """A person who answers each query at once while resamples take seconds: provisional
    queries meanwhile, every posterior written once in the end, and all of it replays."""
    c = d.client
    sid, h = _new(c, domain="cart_pole", selector="qbd", max_queries=3)
    for n in range(3):
        q = _query(c, sid, h)
        assert q["index"] == n
        _answer(c, sid, h, q, "AB"[n % 2])
    assert _status(c, sid, h, lambda s: s["status"] != "active")["status"] == "finished"
    export = _export(c, sid, h)
    assert replay_export(export) >= 1
    posteriors = [s["n_answers"] for s in export["snapshots"]]
    assert len(set(posteriors)) == len(posteriors) and posteriors[-1] == 3
    return export


def an_error_that_comes_back(d: Deployment) -> dict[str, Any]:
    """The resample after an "equal" answer raises twice: the session fails with the error,
    and its owner's retry computes it again and goes on."""
    c = d.client
    sid, h = _new(c)
    _answer(c, sid, h, _query(c, sid, h), "equal")
    s = _status(c, sid, h, lambda s: s["status"] != "active")
    assert s["status"] == "failed", s
    assert s["error"] == ("resampling after 1 answers failed 2 times: "
                          "ValueError: injected fault")
    assert c.get(f"/api/v1/sessions/{sid}/query", headers=h).status_code == 409
    r = c.post(f"/api/v1/sessions/{sid}/retry", headers=h)
    assert r.status_code == 200 and r.json()["status"] == "active", r.text
    assert _query(c, sid, h)["index"] == 1
    return s


def an_error_once(d: Deployment) -> dict[str, Any]:
    """The resample after an "equal" answer raises once: computed again, nobody sees it."""
    c = d.client
    sid, h = _new(c)
    _answer(c, sid, h, _query(c, sid, h), "equal")
    q = _query(c, sid, h)
    assert q["index"] == 1
    s = _status(c, sid, h, lambda s: True)
    assert s["status"] == "active" and s["error"] is None
    return s


def a_resample_that_takes_its_worker_down(d: Deployment) -> dict[str, Any]:
    """The resample after an "equal" answer kills the process computing it, every time: after
    as many lost workers as the failure policy allows, the session fails, saying so, and the
    next worker survives."""
    c = d.client
    sid, h = _new(c)
    _answer(c, sid, h, _query(c, sid, h), "equal")
    s = _status(c, sid, h, lambda s: s["status"] != "active")
    assert s["status"] == "failed", s
    assert s["error"] == (f"the learner process computing the resample after 1 answers died "
                          f"{MAX_WORKER_LOSSES} times in a row (out of memory, or killed): "
                          f"WorkerLost: {WORKER_DIED}")
    return s


def _fault(tmp_path: Path, times: int) -> dict[str, str]:
    return {"TPQ_FAULT_FILE": str(tmp_path / "faults.txt"), "TPQ_FAULT_CHOICE": "equal",
            "TPQ_FAULT_TIMES": str(times)}


SCENARIOS: list[tuple[str, Any, Any, tuple[str, ...]]] = [
    # name, scenario, environment of the processes (from tmp_path), flags of the worker
    ("prepared answers", prepared_answers, lambda p: {}, ()),
    ("faster than the resample", faster_than_the_resample,
     lambda p: {"TPQ_FAULT_SLOW_S": str(SLOW_S)}, ("--no-speculation",)),
    ("an error that comes back", an_error_that_comes_back, lambda p: _fault(p, 2), ()),
    ("an error once", an_error_once, lambda p: _fault(p, 1), ()),
    ("a resample that takes its worker down", a_resample_that_takes_its_worker_down,
     lambda p: _fault(p, MAX_WORKER_LOSSES) | {"TPQ_FAULT_KILL": "1"}, ()),
]


@pytest.mark.parametrize("kind", BACKENDS)
@pytest.mark.parametrize(("scenario", "env", "worker_args"), [s[1:] for s in SCENARIOS],
                         ids=[s[0] for s in SCENARIOS])
def test_each_backend_lives_the_scenario(kind, scenario, env, worker_args, tmp_path, request):
    with deploy(kind, tmp_path, request, env(tmp_path), *worker_args) as d:
        scenario(d)


def test_both_backends_give_the_same_rows_for_the_same_answers(tmp_path, request):
    """A person's prepared answers and an automated session: the same queries and posteriors,
    bit for bit, whichever backend computed them."""
    def rows(e: dict[str, Any]) -> list[Any]:
        return [(q["index"], q["start_state"], q["trajectories"], q["thetas"],
                 q["answer"]["choice"] if q["answer"] else None) for q in e["queries"]] + [
            s["map_theta"] for s in e["snapshots"]]

    seen: dict[str, list[list[Any]]] = {}
    for kind in BACKENDS:
        with deploy(kind, tmp_path / kind, request) as d:
            person = prepared_answers(d)
            sid, h = _new(d.client, expert="automated", max_queries=5, seed=21)
            _status(d.client, sid, h, lambda s: s["status"] == "finished")
            seen[kind] = [rows(person), rows(_export(d.client, sid, h))]
    assert seen["jobs"] == seen["embedded"]

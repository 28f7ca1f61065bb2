"""Load test: N simulated experts on N human-expert sessions against one ``tpq serve`` on loopback.

    python scripts/load_test.py [--experts 20] [--duration 60] [--workers 2] [--domain mountain_car]
                                [--selector qbd] [--out bench/results] [--name load]

Starts ``tpq serve`` on a free 127.0.0.1 port over a fresh SQLite file, creates one session per
expert (Mountain Car, QBD, small learner settings: ``--settings``), and lets every expert answer
each query as soon as it appears (it asks ``GET /query?wait=20``, which the server answers the
moment the query is stored, as the page does; ``--poll-ms`` apart after a 202) until
``--duration`` seconds are over or it has given ``--max-answers``. An expert answers "A" or "B"
at random (its own seeded generator); the learner's work per answer does not depend on which.

Measured, over all experts:

- answers per second (acknowledged answers / duration);
- latency of the answer call (``POST .../answer`` until its 200);
- next-query readiness: from an answer's 200 until ``GET /query`` returns the next query (the
  time a person would wait);
- lost answers: every 200 is compared with the session's export (admin token) after the run;
- how many queries were provisional (posed from reweighted draws because the answer came before
  the sampler had finished, see ``app/learner/embedded.py``);
- with ``--fresh N``: a fresh session's first query while the experts keep the server busy.
  After ``--fresh-after`` seconds of load, N sessions are created one after another (same
  domain, selector and settings), each timed from its POST until ``GET /query`` returns its
  first query, then deleted (so the load stays that of the experts). With ``--heavy N``, the
  first N experts' sessions ask for ``--heavy-settings`` (near the per-session work limit), to
  see that a heavy session delays the others by no more than its share.

The result is printed and written to ``<out>/<name>.json``. Bounded in count and time: the run
stops by itself, and the server is stopped (SIGTERM, then SIGKILL) whatever happens.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import secrets
import signal
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from app.commands._args import domain_name  # noqa: E402
from core.selectors import SELECTOR_NAMES  # noqa: E402
from tests.postgres_support import PostgresServer  # noqa: E402
from tests.server_support import (  # noqa: E402  (the same harness as the fault tests)
    Server,
    start_worker,
    stop_processes,
)

API = "/api/v1/sessions"
#: seconds each ``GET /query`` waits for the query server-side (as the page does)
LONG_POLL_S = 20
#: seconds the end of a run with --max-queries waits for the sessions' last steps
FINISH_WAIT_S = 120.0
#: settings near the per-session work limit (one resample at 100 answers: 4.5e10 of 5e10)
HEAVY = {"n_chains": 64, "n_warmup": 20, "n_samples": 20, "n_leapfrog": 16, "n_references": 16}
HEAVY_MAX_QUERIES = 100
#: creation limits high enough for one client that opens every session of the run
LIMITS_OFF = {"TPQ_MAX_ACTIVE_SESSIONS": "100000", "TPQ_SESSION_RATE": "100000",
              "TPQ_SESSION_BURST": "100000"}
SETTINGS = {"n_chains": 4, "n_samples": 3, "n_warmup": 2, "n_candidates": 4,
            "expert_rollouts": 8, "eval_episodes": 2}


@dataclass
class Expert:
    """One simulated expert and what it measured."""

    index: int
    session_id: str = ""
    headers: dict[str, str] = field(default_factory=dict)
    acked: dict[int, str] = field(default_factory=dict)  # query id -> choice acknowledged
    answer_s: list[float] = field(default_factory=list)
    ready_s: list[float] = field(default_factory=list)
    first_query_s: float | None = None
    errors: list[str] = field(default_factory=list)


def _percentiles(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"n": 0, "p50_ms": None, "p95_ms": None, "max_ms": None, "mean_ms": None}
    a = np.asarray(xs) * 1000.0
    return {"n": int(a.size), "p50_ms": round(float(np.percentile(a, 50)), 2),
            "p95_ms": round(float(np.percentile(a, 95)), 2), "max_ms": round(float(a.max()), 2),
            "mean_ms": round(float(a.mean()), 2)}


class _Replicas:
    """An expert's clients of the API processes: each request goes to the next one in turn (a
    round-robin load balancer), and one that refuses connections (killed) is dropped and the
    request sent to the next. One process: a plain client."""

    def __init__(self, urls: list[str]) -> None:
        self.clients = [httpx.Client(base_url=u, timeout=30.0) for u in urls]
        self.turn = 0

    def request(self, method: str, url: str, **kw: Any) -> httpx.Response:
        while True:
            c = self.clients[self.turn % len(self.clients)]
            self.turn += 1
            try:
                return c.request(method, url, **kw)
            except httpx.TransportError:
                if len(self.clients) == 1:
                    raise
                self.clients.remove(c)  # a dead process: the balancer takes it out

    def get(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("GET", url, **kw)

    def post(self, url: str, **kw: Any) -> httpx.Response:
        return self.request("POST", url, **kw)

    def close(self) -> None:
        for c in self.clients:
            c.close()


def _run_expert(e: Expert, urls: list[str], start: threading.Barrier, stop_at: list[float],
                max_answers: int, poll_s: float, seed: int, think_s: float = 0.0) -> None:
    rng = np.random.default_rng([seed, e.index])
    c = _Replicas(urls)
    try:
        start.wait()
        created = time.monotonic()
        answered_at: float | None = None  # when the previous answer got its 200
        try:
            while time.monotonic() < stop_at[0] and len(e.acked) < max_answers:
                r = c.get(f"{API}/{e.session_id}/query", headers=e.headers,
                          params={"wait": LONG_POLL_S})
                if r.status_code == 202:
                    time.sleep(poll_s)
                    continue
                if r.status_code == 409 and len(e.acked) == max_answers:  # finished
                    break
                if r.status_code != 200:
                    e.errors.append(f"GET query: {r.status_code} {r.text[:200]}")
                    break
                now = time.monotonic()
                if answered_at is None:
                    e.first_query_s = now - created
                else:
                    e.ready_s.append(now - answered_at)
                q = r.json()
                choice = "A" if rng.random() < 0.5 else "B"
                if think_s:  # a person looks at the replay before answering
                    time.sleep(think_s)
                t0 = time.monotonic()
                r = c.post(f"{API}/{e.session_id}/queries/{q['id']}/answer", headers=e.headers,
                           json={"choice": choice, "response_ms": 0})
                answered_at = time.monotonic()
                if r.status_code != 200:
                    e.errors.append(f"POST answer: {r.status_code} {r.text[:200]}")
                    break
                e.answer_s.append(answered_at - t0)
                e.acked[q["id"]] = choice
        except httpx.HTTPError as exc:
            e.errors.append(f"{type(exc).__name__}: {exc}")
    finally:
        c.close()


def _probe_fresh(url: str, body: dict[str, Any], n: int, start_after: float, stop_at: list[float],
                 poll_s: float, times: list[float], errors: list[str]) -> None:
    """Time ``n`` fresh sessions' first queries, one after another, from ``start_after``."""
    time.sleep(max(0.0, start_after - time.monotonic()))
    with httpx.Client(base_url=url, timeout=60.0) as c:
        for _ in range(n):
            if time.monotonic() > stop_at[0]:
                errors.append("fresh probes: the load ended first")
                return
            t0 = time.monotonic()
            r = c.post(API, json=body)
            if r.status_code != 201:
                errors.append(f"fresh POST: {r.status_code} {r.text[:200]}")
                return
            sid, h = r.json()["id"], {"Authorization": f"Bearer {r.json()['token']}"}
            while (q := c.get(f"{API}/{sid}/query", headers=h,
                                params={"wait": LONG_POLL_S})).status_code == 202:
                time.sleep(poll_s)
            if q.status_code != 200:
                errors.append(f"fresh GET query: {q.status_code} {q.text[:200]}")
                return
            times.append(time.monotonic() - t0)
            c.delete(f"{API}/{sid}", headers=h)
            time.sleep(0.5)


def run(args: argparse.Namespace) -> dict[str, Any]:
    settings = json.loads(args.settings)
    heavy = json.loads(args.heavy_settings)
    admin = secrets.token_urlsafe(24)
    tmp = Path(tempfile.mkdtemp(prefix="tpq-load-"))
    env = {"TPQ_ADMIN_TOKEN": admin, **LIMITS_OFF}
    postgres = None
    learners: list[subprocess.Popen[bytes]] = []
    if args.postgres:  # the multi-machine shape: replicas without a learner, tpq workers
        postgres = PostgresServer()
        db_url = postgres.new_database()
        servers = [Server(tmp / "unused.sqlite3", tmp / f"serve{i}.log", database=db_url,
                          args=("--no-workers",), env=env) for i in range(args.replicas)]
    else:
        # the experts and probes all come from this one client: creation limits must not
        # refuse them
        servers = [Server(tmp / "tpq.sqlite3", tmp / "serve.log", workers=args.workers,
                          env=env)]
    server = servers[-1]  # never killed: it reads the exports at the end
    max_queries = args.max_queries or args.max_answers + 1
    experts = [Expert(i) for i in range(args.experts)]
    load_before = os.getloadavg()
    killed: dict[str, float] = {}
    try:
        if postgres is not None:
            from app.jobs import prepare_database

            prepare_database(db_url)
            learners = [start_worker(db_url, tmp / f"worker{i}.log", args.stalled_after,
                                     "--log-level", "warning",
                                     *(["--no-speculation"] if args.no_speculation else []))
                        for i in range(args.learner_workers)]
        for srv in servers:
            srv.start()
        with httpx.Client(base_url=server.url, timeout=30.0) as c:
            for e in experts:
                r = c.post(API, json={"domain": args.domain, "selector": args.selector,
                                      "expert": "human", "seed": args.seed + e.index,
                                      **({"max_queries": HEAVY_MAX_QUERIES, "settings": heavy}
                                         if e.index < args.heavy else
                                         {"max_queries": max_queries,
                                          "settings": settings})})
                r.raise_for_status()
                e.session_id = r.json()["id"]
                e.headers = {"Authorization": f"Bearer {r.json()['token']}"}
        start = threading.Barrier(len(experts) + 1)
        stop_at = [0.0]
        threads = [threading.Thread(target=_run_expert, daemon=True,
                                    args=(e, [x.url for x in servers], start, stop_at,
                                          min(args.max_answers, max_queries),
                                          args.poll_ms / 1000.0, args.seed, args.think))
                   for e in experts]
        fresh_s: list[float] = []
        fresh_errors: list[str] = []
        body = {"domain": args.domain, "selector": args.selector, "expert": "human",
                "max_queries": args.max_answers + 1, "settings": settings}
        stop_at[0] = time.monotonic() + args.duration
        if args.fresh:
            threads.append(threading.Thread(
                target=_probe_fresh, daemon=True,
                args=(server.url, body, args.fresh, time.monotonic() + args.fresh_after, stop_at,
                      args.poll_ms / 1000.0, fresh_s, fresh_errors)))
        if args.kill_at:
            def kill() -> None:  # a learner worker and an API process, mid-run
                time.sleep(args.kill_at)
                if learners:
                    learners[0].send_signal(signal.SIGKILL)
                    killed["worker_at_s"] = round(time.monotonic() - t_start, 2)
                if len(servers) > 1:
                    servers[0].kill()
                    killed["api_at_s"] = round(time.monotonic() - t_start, 2)

            threads.append(threading.Thread(target=kill, daemon=True))
        for t in threads:
            t.start()
        t_start = time.monotonic()
        start.wait()
        for t in threads:
            t.join(timeout=max(0.0, stop_at[0] - time.monotonic()) + 60.0)
        elapsed = time.monotonic() - t_start
        stuck = sum(t.is_alive() for t in threads)
        # lost answers: every acknowledged answer must be in the export, as acknowledged
        lost = extra = provisional = duplicates = unfinished = 0
        with httpx.Client(base_url=server.url, timeout=60.0,
                          headers={"Authorization": f"Bearer {admin}"}) as c:
            if args.max_queries:  # the last answers' steps end the sessions: wait for them
                deadline = time.monotonic() + FINISH_WAIT_S
                while time.monotonic() < deadline and any(
                        c.get(f"{API}/{e.session_id}/export").json()["session"]["status"]
                        == "active"
                        for e in experts):
                    time.sleep(0.5)
            for e in experts:
                export = c.get(f"{API}/{e.session_id}/export")
                export.raise_for_status()
                queries = export.json()["queries"]
                stored = {q["id"]: q["answer"]["choice"] for q in queries if q["answer"] is not None}
                lost += sum(stored.get(qid) != ch for qid, ch in e.acked.items())
                extra += len(set(stored) - set(e.acked))
                provisional += sum(q["provisional"] is not None for q in queries)
                indices = [q["index"] for q in queries]
                duplicates += len(indices) - len(set(indices))
                unfinished += export.json()["session"]["status"] != "finished"
    finally:
        for srv in servers:
            srv.stop()
        stop_processes(learners)
        if postgres is not None:
            postgres.stop()
    answers = sum(len(e.acked) for e in experts)
    per_expert = [len(e.acked) for e in experts]
    result = {
        "benchmark": "load",
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "experts": args.experts,
        "duration_s": round(elapsed, 2),
        "server": ({"command": "tpq serve --no-workers", "replicas": args.replicas,
                    "learner_workers": args.learner_workers, "host": "127.0.0.1",
                    "speculation": not args.no_speculation,
                    "database": "postgresql (tests/postgres_support.py: unix socket, fsync off)"}
                   if args.postgres else
                   {"command": "tpq serve", "compute_workers": args.workers, "host": "127.0.0.1",
                    "database": "sqlite (fresh file)"}),
        "max_queries": max_queries,
        "killed": killed or None,
        "sessions_not_finished": unfinished if args.max_queries else None,
        "duplicate_queries": duplicates,
        "session": {"domain": args.domain, "selector": args.selector, "settings": settings},
        "heavy_sessions": {"n": args.heavy, "settings": heavy} if args.heavy else None,
        "poll_ms": args.poll_ms,
        "think_s": args.think,
        "answers": answers,
        "answers_per_s": round(answers / elapsed, 2),
        "answers_per_expert": {"min": min(per_expert), "max": max(per_expert)},
        "answer_call": _percentiles([x for e in experts for x in e.answer_s]),
        "next_query_ready": _percentiles([x for e in experts for x in e.ready_s]),
        "first_query": _percentiles([e.first_query_s for e in experts if e.first_query_s is not None]),
        "fresh_session_first_query": _percentiles(fresh_s) | {"after_s": args.fresh_after},
        "provisional_queries": provisional,
        "lost_answers": lost,
        "unacknowledged_stored": extra,
        "errors": ([err for e in experts for err in e.errors] + fresh_errors)[:20],
        "stuck_experts": stuck,
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_before": [round(x, 2) for x in load_before],
                    "loadavg_after": [round(x, 2) for x in os.getloadavg()]},
    }
    return result


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--experts", type=int, default=20, help="experts = sessions (default: %(default)s)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds (default: %(default)s)")
    p.add_argument("--max-answers", type=int, default=5000, help="per expert (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="tpq serve --workers (default: %(default)s)")
    p.add_argument("--domain", default="mountain_car", type=domain_name)
    p.add_argument("--selector", default="qbd", choices=SELECTOR_NAMES)
    p.add_argument("--settings", default=json.dumps(SETTINGS), help="learner settings, JSON")
    p.add_argument("--heavy", type=int, default=0, help="experts whose sessions ask for heavy work")
    p.add_argument("--heavy-settings", default=json.dumps(HEAVY),
                   help="their learner settings, JSON (default: %(default)s)")
    p.add_argument("--postgres", action="store_true",
                   help="a fresh PostgreSQL server, --replicas API processes without a learner "
                        "(tpq serve --no-workers) and --learner-workers tpq worker processes")
    p.add_argument("--replicas", type=int, default=2, help="with --postgres (default: %(default)s)")
    p.add_argument("--learner-workers", type=int, default=1,
                   help="tpq worker processes, with --postgres (default: %(default)s)")
    p.add_argument("--no-speculation", action="store_true",
                   help="with --postgres: tpq worker --no-speculation (no answers prepared ahead)")
    p.add_argument("--stalled-after", type=float, default=5.0,
                   help="tpq worker --stalled-after, with --postgres (default: %(default)s)")
    p.add_argument("--kill-at", type=float, default=0.0,
                   help="seconds into the run to SIGKILL one worker and one API process (0: none)")
    p.add_argument("--max-queries", type=int, default=0,
                   help="queries per session (0: one more than --max-answers, never finishing)")
    p.add_argument("--poll-ms", type=float, default=5.0, help="GET /query interval while 202")
    p.add_argument("--think", type=float, default=0.0, metavar="S",
                   help="seconds each expert looks at a query before answering (default: 0)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fresh", type=int, default=0,
                   help="fresh sessions whose first query is timed under the load (default: none)")
    p.add_argument("--fresh-after", type=float, default=10.0,
                   help="seconds of load before the first fresh session (default: %(default)s)")
    p.add_argument("--out", type=Path, default=ROOT / "bench" / "results")
    p.add_argument("--name", default="load", help="result file <out>/<name>.json (default: %(default)s)")
    args = p.parse_args(argv)
    if args.fresh < 0:
        p.error(f"--fresh must be >= 0, got {args.fresh}")
    for name in ("experts", "max_answers"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1, got {getattr(args, name)}")
    if not 0 < args.duration <= 3600:
        p.error(f"--duration must lie in (0, 3600], got {args.duration}")
    result = run(args)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"{args.name}.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0 if result["lost_answers"] == 0 and not result["errors"] else 1


if __name__ == "__main__":
    sys.exit(main())

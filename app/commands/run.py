"""``tpq run --domain D --selector S --queries Q --seed N [--db URL]``: one automated session.

Drives a session answered by the automated expert from start to end through the same service
layer and database as the web app (:class:`app.sessions.service.Service`), printing one line per answer:
the answer, the sampler's diagnostics and the MAP policy's estimated return. The same seed gives
the same answers and MAP policies as one run of ``tpq experiment`` (both follow
:mod:`core.protocol`). Stopped early, the session stays active: ``tpq serve`` on the same
database finishes it.

``--set NAME=VALUE`` (repeatable) overrides a field of the domain's ``LearnerConfig``.
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

from app.commands._args import domain_name, expert_noise, learner_setting, session_body

__all__ = ["register", "run"]

#: the longest a single step may take before tpq run gives up (seconds)
STEP_TIMEOUT = 3600.0


def register(subparsers: argparse._SubParsersAction) -> None:
    from core.learner import NOISE_PRESETS
    from core.selector_registry import SELECTORS

    p = subparsers.add_parser(
        "run", help="drive one automated-expert session end to end", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--domain", required=True, type=domain_name, metavar="NAME",
                   help="a domain of tpq domains, or gymnasium:<env id>")
    p.add_argument("--selector", required=True, choices=tuple(SELECTORS))
    p.add_argument("--queries", type=int, required=True, help="number of queries to answer")
    p.add_argument("--seed", type=int, required=True, help="seed of every random choice")
    p.add_argument("--db", metavar="URL", help="SQLAlchemy database URL (default: as tpq serve)")
    p.add_argument("--noise", default="probit", type=expert_noise, metavar="PRESET",
                   help=f"the expert's answer noise: {', '.join(NOISE_PRESETS)}, or with its "
                        "parameter, e.g. mistake:0.2, probit:3")
    p.add_argument("--set", dest="settings", action="append", type=learner_setting, default=[],
                   metavar="NAME=VALUE", help="override a LearnerConfig field")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.sessions.service import Service
    from app.settings import Settings
    from db import crud
    from db.engine import make_engine
    from db.migrate import upgrade

    body = session_body(
        domain=args.domain, selector=args.selector, expert="automated", expert_noise=args.noise,
        seed=args.seed, max_queries=args.queries, settings=dict(args.settings),
    )

    settings = Settings.from_env(database_url=args.db)
    engine = make_engine(settings.database_url)
    upgrade(engine)
    service = Service(engine)
    with service.sessionmaker() as db:
        view, _ = service.create_session(db, body)
    sid = view.id
    print(f"tpq run: session {sid} ({args.domain}, {args.selector}, seed {args.seed}, "
          f"{view.segment_length} steps per run) in {settings.database_url}", flush=True)
    service.start(resume=False)
    t0 = time.perf_counter()
    try:
        for n in range(args.queries + 1):

            def evaluated(db: Any, row: Any, n: int = n) -> bool:
                snap = crud.get_snapshot(db, row.id, n)
                return row.status == "failed" or (snap is not None and snap.estimated_return is not None)

            if not service.wait(sid, evaluated, STEP_TIMEOUT):
                raise RuntimeError(f"step {n} of session {sid} took more than {STEP_TIMEOUT} s")
            with service.sessionmaker() as db:
                row = crud.get_session(db, sid)
                assert row is not None
                if row.status == "failed":
                    print(f"tpq run: session {sid} failed: {row.error}", flush=True)
                    return 1
                snap = crud.get_snapshot(db, sid, n)
                history = crud.answered_history(db, sid)
                assert snap is not None
                choice = history[n - 1][1].choice if n else "-"
                print(
                    f"answers {n:4d}/{args.queries}  last {choice:5s}  "
                    f"acceptance {snap.acceptance:.2f}  ess {snap.ess:7.1f}  "
                    f"MAP return {snap.estimated_return:9.2f} ± {snap.return_std:.2f}  "
                    f"[{time.perf_counter() - t0:7.1f} s]",
                    flush=True,
                )
        with service.sessionmaker() as db:
            final = crud.latest_snapshot(db, sid)
            answers = "".join(r.choice[0] for _, r in crud.answered_history(db, sid))
        assert final is not None
        print(f"tpq run: finished; answers {answers}", flush=True)
        print(f"MAP theta {json.dumps(final.map_theta)}", flush=True)
        return 0
    finally:
        service.stop()
        engine.dispose()

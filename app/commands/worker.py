"""``tpq worker --db URL``: a process that runs tpq's jobs from a PostgreSQL database.

    tpq worker --db postgresql+psycopg://tpq@dbhost/tpq          # one per core, any machine

Start as many as there are cores, on any machine that reaches the database; each runs one job
at a time (they are CPU-bound). The jobs: the learner's work for the sessions of API processes
started with ``tpq serve --no-workers`` (queue ``learner``), and the runs of
``tpq experiment --db URL`` (queue ``experiments``). A stop
(SIGINT, SIGTERM) lets the running job finish; a worker that dies (SIGKILL, a lost machine) is
noticed ``--stalled-after`` seconds after its last heartbeat, and another worker redoes its job.
A database that restarts or drops the connection does not end a worker: it reconnects, backing
off up to 30 s between tries, for as long as it takes (or ``--give-up-after`` seconds), and
exits with status 1 only when it cannot go on (a wrong database, role or password).
The URL may also come from ``TPQ_DATABASE_URL``. See docs/deploy.md.
"""

from __future__ import annotations

import argparse
import logging
import os

__all__ = ["register", "run"]


def register(subparsers: argparse._SubParsersAction) -> None:
    from app.queues import EXPERIMENTS_QUEUE, LEARNER_QUEUE, STALLED_AFTER_S

    p = subparsers.add_parser("worker", help="run jobs from a PostgreSQL database",
                              description=__doc__.splitlines()[0])
    p.add_argument("--db", metavar="URL", default=None,
                   help="PostgreSQL URL, postgresql+psycopg://... (default: $TPQ_DATABASE_URL)")
    p.add_argument("--queues", default=f"{LEARNER_QUEUE},{EXPERIMENTS_QUEUE}",
                   help="comma-separated queues to take jobs from (default: %(default)s)")
    p.add_argument("--stalled-after", type=float, default=STALLED_AFTER_S, metavar="S",
                   help="seconds without a heartbeat after which a worker's job is redone "
                        "(default: %(default)s)")
    p.add_argument("--give-up-after", type=float, default=None, metavar="S",
                   help="exit with status 1 after S seconds without the database (default: "
                        "keep trying; a wrong database, role or password exits at once)")
    p.add_argument("--no-speculation", action="store_true",
                   default=os.environ.get("TPQ_NO_SPECULATION") == "1",
                   help="do not prepare both answers to a person's query ahead of the answer "
                        "(by default idle workers do; also TPQ_NO_SPECULATION=1)")
    p.add_argument("--log-level", default="info", choices=("error", "warning", "info", "debug"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.commands._args import CommandFailed, database_errors
    from app.jobs import conninfo
    from app.learner.job_tasks import register_tasks
    from app.queues import EXPERIMENTS_QUEUE, LEARNER_QUEUE
    from app.worker import WorkerCannotGoOn, run_worker

    url = args.db or os.environ.get("TPQ_DATABASE_URL")
    if not url:
        raise ValueError("--db URL (or TPQ_DATABASE_URL) is required: the PostgreSQL database "
                         "holding the jobs")
    conninfo(url)  # not PostgreSQL: an error naming the URL
    queues = [q.strip() for q in args.queues.split(",") if q.strip()]
    known = (LEARNER_QUEUE, EXPERIMENTS_QUEUE)
    bad = [q for q in queues if q not in known]
    if bad or not queues:
        raise ValueError(f"unknown queue {bad[0] if bad else args.queues!r}; known: "
                         f"{', '.join(known)}")
    if not args.stalled_after > 0:
        raise ValueError(f"--stalled-after must be > 0 seconds, got {args.stalled_after}")
    if args.give_up_after is not None and not args.give_up_after > 0:
        raise ValueError(f"--give-up-after must be > 0 seconds, got {args.give_up_after}")
    logging.basicConfig(level=args.log_level.upper(),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    with database_errors(url):
        try:
            run_worker(url, queues, args.stalled_after, speculate=not args.no_speculation,
                       give_up_after=args.give_up_after, register=[register_tasks])
        except WorkerCannotGoOn as exc:
            raise CommandFailed(str(exc)) from None
    return 0

"""``tpq serve [--host H] [--port P] [--db URL] [--data-dir DIR] [--workers N] [--no-workers]``:
the web app.

The database is any SQLAlchemy URL (``--db`` > ``TPQ_DATABASE_URL`` > a SQLite file in the data
folder); it is migrated to the newest schema at start-up, and unfinished sessions resume. A file
that is not a tpq database (corrupted, or another program's) is refused and left untouched.
Access: ``TPQ_ADMIN_TOKEN``, ``TPQ_CORS_ORIGINS``, ``TPQ_MAX_BODY_BYTES`` (see app/settings.py).
"""

from __future__ import annotations

import argparse

__all__ = ["register", "run", "GRACEFUL_SHUTDOWN_S"]

#: seconds a stop (SIGINT, SIGTERM) waits for open requests before closing them
GRACEFUL_SHUTDOWN_S = 5


def register(subparsers: argparse._SubParsersAction) -> None:
    from app.settings import DEFAULT_HOST, DEFAULT_PORT

    p = subparsers.add_parser("serve", help="run the web app and REST API", description=__doc__)
    p.add_argument("--host", default=DEFAULT_HOST,
                   help="interface to listen on (default: %(default)s, this machine only)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="TCP port (default: %(default)s)")
    p.add_argument("--db", metavar="URL", help="SQLAlchemy database URL")
    p.add_argument("--data-dir", metavar="DIR", help="folder of the default SQLite file (./data)")
    p.add_argument("--workers", type=int, default=2, metavar="N",
                   help="processes for the learner's computations, 0 = a thread (default: %(default)s)")
    p.add_argument("--no-workers", action="store_true",
                   help="run no learner here: defer its work to `tpq worker` processes through "
                        "the PostgreSQL database (--db); any number of such API processes serve "
                        "the same sessions (docs/deploy.md)")
    p.add_argument("--log-level", default="info", choices=("critical", "error", "warning", "info", "debug"))
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.settings import Settings
    from db.engine import make_engine

    if not 0 < args.port < 65536:
        raise ValueError(f"--port must lie in 1..65535, got {args.port}")
    if args.workers < 0:
        raise ValueError(f"--workers must be >= 0, got {args.workers}")
    flags = {"learner_jobs": True} if args.no_workers else {}
    settings = Settings.from_env(
        data_dir=args.data_dir, database_url=args.db, compute_workers=args.workers, **flags
    )
    # a bad URL or a database file that is not tpq's fails here, naming itself, before the
    # (slow) import of the web app
    make_engine(settings.database_url).dispose()

    import uvicorn

    from app.main import create_app

    print(f"tpq serve: database {settings.database_url}; http://{args.host}:{args.port}/docs", flush=True)
    # a stop waits this long for open requests (a replay held open for the next query may wait
    # for minutes), then the worker processes are ended and the learner's threads stop
    uvicorn.run(create_app(settings), host=args.host, port=args.port, log_level=args.log_level,
                timeout_graceful_shutdown=GRACEFUL_SHUTDOWN_S)
    return 0

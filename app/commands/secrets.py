"""``tpq secrets rotate --db URL``: a new key for the replays' signed links, without downtime.

The keys live in the database's ``link_keys`` table, shared by every API process on it
(:mod:`app.replay.signing`). ``rotate`` makes a new key, which signs from then on; the key before
it still opens the links it signed until they expire (at most 11.5 minutes), every process
takes the new key up within 30 s without a restart, and keys retired longer ago are removed.
``rotate --revoke`` removes every older key at once instead: every link made so far stops
opening within 30 s (the pages fetch new ones). ``list`` shows the keys (never their secrets);
``new`` prints a secret for ``TPQ_LINK_SECRET``, for operators who keep secrets outside the
database (docs/deploy.md). The URL may also come from ``TPQ_DATABASE_URL``.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

__all__ = ["register"]


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser("secrets", help="the keys of the replays' signed links",
                              description=__doc__,
                              formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="secrets_command", required=True, metavar="ACTION")
    r = sub.add_parser("rotate", help="make a new signing key (the old one fades out)")
    r.add_argument("--revoke", action="store_true",
                   help="remove every older key now: every link made so far stops opening")
    ls = sub.add_parser("list", help="the keys: id, made, signing or until when they verify")
    for s in (r, ls):
        s.add_argument("--db", metavar="URL", default=None,
                       help="the database (default: $TPQ_DATABASE_URL, else the SQLite file of "
                            "$TPQ_DATA_DIR)")
        s.set_defaults(func=_run)
    n = sub.add_parser("new", help="print a new secret for TPQ_LINK_SECRET")
    n.set_defaults(func=_new)


def _new(args: argparse.Namespace) -> int:
    from app.replay.signing import new_secret

    print(new_secret().hex())
    return 0


def _utc(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(t))


def _run(args: argparse.Namespace) -> int:
    from app.commands._args import database_errors
    from app.replay import signing
    from app.settings import Settings
    from db.engine import make_engine, make_sessionmaker
    from db.migrate import upgrade

    url = Settings.from_env(database_url=args.db).database_url
    if os.environ.get("TPQ_LINK_SECRET", "").strip():
        print("tpq secrets: TPQ_LINK_SECRET is set: processes that read it sign with it, not "
              "with the database's keys; rotate those by changing it (docs/deploy.md)",
              file=sys.stderr)
    with database_errors(url):
        engine = make_engine(url)
        try:
            upgrade(engine)
            maker = make_sessionmaker(engine)
            if args.secrets_command == "rotate":
                kid, gone = signing.rotate(maker, revoke=args.revoke)
                print(f"tpq secrets rotate: key {kid} signs replay links from now on "
                      f"(every API process takes it up within {signing.REFRESH_S} s)")
                if gone:
                    print(f"removed key(s) {', '.join(gone)}"
                          + (": the links they signed stop opening" if args.revoke else ""))
                if not args.revoke:
                    until = time.time() + signing.KEY_GRACE_S
                    print(f"older keys open the links they signed until {_utc(until)} at most")
                return 0
            with maker() as db:
                keys = signing.database_keys(db)
                db.commit()
        finally:
            engine.dispose()
    now = time.time()
    for k in keys:
        assert k.created is not None
        state = ("signs" if k.retired is None
                 else f"verifies until {_utc(k.retired + signing.KEY_GRACE_S)}"
                 if k.accepted(now) else "retired (verifies nothing)")
        print(f"key {k.kid}  made {_utc(k.created)}  {state}")
    if not keys:
        print("no keys yet: the first API process to start makes one")
    return 0

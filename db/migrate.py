"""Schema migrations (Alembic), run programmatically: no ``alembic.ini`` is needed.

``upgrade(engine)`` brings any database (an empty file included) to the newest revision; the web
app calls it at start-up. To write a new revision after changing :mod:`db.models`::

    python -m db.migrate revision "add a column" [URL]   # autogenerates against ./data/tpq.sqlite3
"""

from __future__ import annotations

import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, text

__all__ = ["alembic_config", "upgrade", "advisory_lock", "head_revision", "current_revision"]

MIGRATIONS = Path(__file__).resolve().parent / "migrations"
#: PostgreSQL advisory lock key held while migrating ("tpqm")
MIGRATION_LOCK = 0x7470_716D


def alembic_config(engine: Engine | None = None) -> Config:
    """An Alembic config pointing at ``db/migrations``, bound to ``engine`` if given."""
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    if engine is not None:
        # '%' is configparser's interpolation sign; URLs have it (a socket path, a password)
        url = engine.url.render_as_string(hide_password=False).replace("%", "%%")
        config.set_main_option("sqlalchemy.url", url)
        config.attributes["engine"] = engine
    return config


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Migrate the database behind ``engine`` to ``revision`` (default: the newest).

    On PostgreSQL under an advisory lock: processes that start together on one database (the
    web app and its workers) would otherwise race to create the same tables. (SQLite's write
    lock already serialises them.)"""
    if engine.dialect.name != "postgresql":
        command.upgrade(alembic_config(engine), revision)
        return
    with advisory_lock(engine, MIGRATION_LOCK):
        command.upgrade(alembic_config(engine), revision)


@contextmanager
def advisory_lock(engine: Engine, key: int) -> Iterator[None]:
    """Hold PostgreSQL's session advisory lock ``key`` on a connection of its own for the
    block, so that processes doing the same one-time setup take turns."""
    with engine.connect() as lock:
        lock.execute(text("SELECT pg_advisory_lock(:k)"), {"k": key})
        lock.commit()
        try:
            yield
        finally:
            lock.execute(text("SELECT pg_advisory_unlock(:k)"), {"k": key})
            lock.commit()


def head_revision() -> str:
    """The newest revision in ``db/migrations/versions``."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    assert head is not None
    return head


def current_revision(engine: Engine) -> str | None:
    """The revision the database is at (``None`` for an empty database)."""
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def _main(argv: list[str]) -> int:
    from db.engine import default_url, make_engine

    if len(argv) not in (2, 3) or argv[0] != "revision":
        print("usage: python -m db.migrate revision MESSAGE [DATABASE_URL]", file=sys.stderr)
        return 2
    engine = make_engine(argv[2] if len(argv) == 3 else default_url("data"))
    upgrade(engine)
    command.revision(alembic_config(engine), message=argv[1], autogenerate=True)
    return 0


if __name__ == "__main__":
    sys.exit(_main(sys.argv[1:]))

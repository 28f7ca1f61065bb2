"""Engine and session factories from a SQLAlchemy URL.

Any SQLAlchemy URL works. The SQLite specifics live here and only here: the file's folder is
created, the journal is WAL (readers never block the writer), foreign keys are enforced, and
every transaction starts with ``BEGIN IMMEDIATE`` so that a read-then-write transaction never
fails half-way on a lock upgrade when several threads write (it waits ``busy_timeout`` instead).
Transactions on a :func:`read_only` engine start with a plain ``BEGIN``: in WAL mode they never
block a writer, nor wait for one. Transactions on a :func:`derived` engine write only what can
be computed again from the rest (posteriors, queries, the automated expert's answers), so they
commit with ``synchronous=NORMAL``: no fsync per commit (the learner's commits were a third of
its time under load), still safe against a crash of the process; only a power cut may lose the
last of them, and the next commit with the default ``FULL`` (a person's answer) syncs them too.

Before an existing SQLite file is opened for writing it is checked read-only
(:func:`check_sqlite_file`): a corrupted file, or another program's database, is refused with a
``ValueError`` and left byte for byte as it was (opening it normally would already switch its
journal to WAL, i.e. rewrite its header).
"""

from __future__ import annotations

import sqlite3
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import make_url
from sqlalchemy.exc import ArgumentError, NoSuchModuleError
from sqlalchemy.orm import Session, sessionmaker

from db.models import Base

__all__ = ["default_url", "make_engine", "make_sessionmaker", "read_only", "derived",
           "check_sqlite_file"]

BUSY_TIMEOUT_MS = 30_000
#: execution option marking transactions that only read (other backends ignore it)
READ_ONLY_OPTION = "tpq_read_only"
#: execution option marking transactions that write only recomputable rows (SQLite only)
DERIVED_OPTION = "tpq_derived"
_SQLITE_MAGIC = b"SQLite format 3\x00"
#: tables of SQLite and Alembic that a tpq database holds besides :mod:`db.models`'
_BOOKKEEPING_TABLES = {"sqlite_sequence", "sqlite_stat1", "alembic_version"}


def check_sqlite_file(path: str | Path) -> None:
    """Refuse a file that is neither absent/empty nor a sound tpq SQLite database.

    Only reads (a read-only connection): raises ``ValueError`` naming the file and the problem
    for a folder, a file that is not SQLite, a corrupted one (``PRAGMA quick_check``), or a
    SQLite database of another program (tables tpq does not know, or no ``alembic_version``).
    """
    path = Path(path).expanduser()
    if not path.exists():
        return
    if not path.is_file():
        raise ValueError(f"the database path {str(path)!r} is not a file")
    if path.stat().st_size == 0:
        return  # an empty file is an empty SQLite database
    with path.open("rb") as f:
        header = f.read(len(_SQLITE_MAGIC))
    if header != _SQLITE_MAGIC:
        raise ValueError(
            f"{str(path)!r} is not a SQLite database (it starts with {header!r}); refusing to open it"
        )
    try:
        conn = sqlite3.connect(f"{path.resolve().as_uri()}?mode=ro", uri=True)
        try:
            tables = {r[0] for r in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
            problems = [r[0] for r in conn.execute("PRAGMA quick_check(5)")]
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{str(path)!r} is a corrupted SQLite database ({exc}); refusing to open it") from None
    if problems != ["ok"]:
        raise ValueError(
            f"{str(path)!r} is a corrupted SQLite database ({'; '.join(problems)}); refusing to open it"
        )
    foreign = sorted(tables - set(Base.metadata.tables) - _BOOKKEEPING_TABLES)
    if foreign or (tables and "alembic_version" not in tables):
        raise ValueError(
            f"{str(path)!r} is not a tpq database (tables: {', '.join(sorted(tables))}); "
            "refusing to open it"
        )


def default_url(data_dir: str | Path) -> str:
    """The default database: ``<data_dir>/tpq.sqlite3``."""
    return f"sqlite:///{Path(data_dir) / 'tpq.sqlite3'}"


def make_engine(url: str, **kwargs: Any) -> Engine:
    """An engine for ``url``; raises ``ValueError`` naming a URL SQLAlchemy cannot parse."""
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy.exc.ArgumentError and friends
        raise ValueError(f"not a database URL: {url!r} ({exc})") from None
    if parsed.get_backend_name() != "sqlite":
        try:
            return create_engine(parsed, pool_pre_ping=True, **kwargs)
        except (ArgumentError, NoSuchModuleError, ImportError) as exc:  # unknown dialect/driver
            raise ValueError(f"cannot open database URL {url!r}: {exc}") from None

    database = parsed.database or ""
    in_memory = database in ("", ":memory:") or database.startswith("file::memory:")
    if not in_memory:
        check_sqlite_file(database)
        Path(database).expanduser().parent.mkdir(parents=True, exist_ok=True)
    connect_args = {"check_same_thread": False, "timeout": BUSY_TIMEOUT_MS / 1000}
    engine = create_engine(parsed, connect_args=connect_args, **kwargs)

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # take over transaction control from the driver (see the module docstring)
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        if not in_memory:
            cursor.execute("PRAGMA journal_mode=WAL")
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute(f"PRAGMA busy_timeout={BUSY_TIMEOUT_MS}")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(connection: Any) -> None:
        options = connection.get_execution_options()
        if options.get(READ_ONLY_OPTION, False):
            connection.exec_driver_sql("BEGIN")
            return
        sync = "NORMAL" if options.get(DERIVED_OPTION, False) else "FULL"
        connection.exec_driver_sql(f"PRAGMA synchronous={sync}")  # outside a transaction only
        connection.exec_driver_sql("BEGIN IMMEDIATE")

    return engine


def read_only(engine: Engine) -> Engine:
    """The same engine (same pool) for transactions that only read."""
    return engine.execution_options(**{READ_ONLY_OPTION: True})


def derived(engine: Engine) -> Engine:
    """The same engine (same pool) for transactions that write only recomputable rows."""
    return engine.execution_options(**{DERIVED_OPTION: True})


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    """Sessions whose objects stay readable after commit (the service hands them to routes)."""
    return sessionmaker(engine, expire_on_commit=False)

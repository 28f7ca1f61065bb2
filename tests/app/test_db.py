"""Storage: migrations, SQLite settings, constraints, exact array round trips, helpers never commit."""

from __future__ import annotations

import numpy as np
import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect, text
from sqlalchemy.exc import IntegrityError

from db import crud
from db.engine import derived, make_engine, make_sessionmaker, read_only
from db.migrate import current_revision, head_revision, upgrade
from db.models import Base, SessionRow
from tests.sessions_support import db_url


def _url(tmp_path, backend: str, name: str) -> str:
    """A new database: a SQLite file ``name`` in ``tmp_path``, or the test's PostgreSQL one."""
    return db_url(tmp_path) if backend == "postgresql" else f"sqlite:///{tmp_path / name}"


@pytest.fixture
def engine(tmp_path, backend):
    e = make_engine(_url(tmp_path, backend, "sub/db.sqlite3"))
    upgrade(e)
    yield e
    e.dispose()


def _session(sid: str = "s1") -> SessionRow:
    return SessionRow(id=sid, domain="mountain_car", selector="qbd", settings={"learner": {}},
                      seed=1, expert="human", status="active", token_hash="0" * 64, max_queries=3)


def _arrays() -> dict:
    return dict(start_state=[0.0, 0.0], states=[[[0.0, 0.0]] * 2] * 2, actions=[[0], [1]],
                thetas=[[[0.0]]] * 2)


def test_migrations_upgrade_an_empty_file_to_head(tmp_path, backend):
    (tmp_path / "empty.sqlite3").touch()
    e = make_engine(_url(tmp_path, backend, "empty.sqlite3"))
    assert current_revision(e) is None
    upgrade(e)
    assert current_revision(e) == head_revision()
    assert set(inspect(e).get_table_names()) >= {
        "sessions", "queries", "responses", "posterior_snapshots", "alembic_version"
    }
    with e.connect() as conn:  # the migrated schema is exactly what the models declare
        assert compare_metadata(MigrationContext.configure(conn), Base.metadata) == []
    e.dispose()


def test_a_database_of_the_first_schema_upgrades_with_its_queries_intact(tmp_path, backend):
    """A file written by revision 0001 (whose queries have no ``provisional``) opens after the
    upgrade: its rows are all there, and its queries read as selected from their posterior."""
    e = make_engine(_url(tmp_path, backend, "old.sqlite3"))
    upgrade(e, "0001")
    with e.begin() as conn:
        conn.execute(text(
            "INSERT INTO sessions (id, domain, selector, settings, seed, expert, status, "
            "token_hash, max_queries, created_at) VALUES ('old', 'mountain_car', 'qbd', '{}', 1, "
            "'human', 'active', :h, 3, '2026-12-01 00:00:00')"), {"h": "0" * 64})
        conn.execute(text(
            "INSERT INTO queries (session_id, \"index\", start_state, states, actions, thetas, "
            "created_at) VALUES ('old', 0, '[0.5]', '[[[0.5]], [[0.25]]]', '[[], []]', "
            "'[[[1.0]], [[2.0]]]', '2026-12-01 00:00:01')"))
    upgrade(e)
    assert current_revision(e) == head_revision()
    with make_sessionmaker(e)() as db:
        (q,) = crud.list_queries(db, "old")
        assert q.states == [[[0.5]], [[0.25]]] and q.thetas == [[[1.0]], [[2.0]]]
        assert q.provisional is None
    e.dispose()


def test_upgrade_again_keeps_the_data(engine):
    Session = make_sessionmaker(engine)
    with Session.begin() as db:
        db.add(_session())
    upgrade(engine)
    with Session() as db:
        assert crud.get_session(db, "s1") is not None


@pytest.mark.sqlite_only
def test_sqlite_runs_in_wal_mode_with_foreign_keys(engine):
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    with pytest.raises(IntegrityError), make_sessionmaker(engine).begin() as db:
        crud.add_query(db, "no-such-session", 0, **_arrays())


@pytest.mark.sqlite_only
def test_only_recomputable_writes_skip_the_fsync(engine):
    # PRAGMA synchronous: 1 NORMAL (no fsync per commit, safe against a process crash), 2 FULL
    def sync(e) -> int:
        with make_sessionmaker(e).begin() as db:
            return db.execute(text("PRAGMA synchronous")).scalar_one()

    assert [sync(engine), sync(derived(engine)), sync(engine)] == [2, 1, 2]
    assert sync(read_only(engine)) in (1, 2)  # reads commit nothing


def test_one_response_per_query_and_only_known_choices(engine):
    Session = make_sessionmaker(engine)
    with Session.begin() as db:
        db.add(_session())
        db.flush()
        qid = crud.add_query(db, "s1", 0, **_arrays()).id
    with Session.begin() as db:
        crud.add_response(db, crud.get_query(db, "s1", qid), "A", 5)
    with pytest.raises(IntegrityError), Session.begin() as db:
        crud.add_response(db, crud.get_query(db, "s1", qid), "B", 5)
    with pytest.raises(IntegrityError), Session.begin() as db:
        q = crud.add_query(db, "s1", 1, **_arrays())
        crud.add_response(db, q, "maybe", 5)
    with Session() as db:
        assert [(q.index, r.choice) for q, r in crud.answered_history(db, "s1")] == [(0, "A")]
        assert len(crud.list_queries(db, "s1")) == 1  # the failed transaction left nothing


def test_helpers_never_commit(engine):
    Session = make_sessionmaker(engine)
    with Session() as db:
        db.add(_session())
        db.flush()
        crud.add_query(db, "s1", 0, **_arrays())
        crud.add_snapshot(db, "s1", 0, map_theta=[[0.0]], acceptance=1.0, ess=1.0, seconds=0.0,
                          posterior={})
        db.rollback()
    with engine.connect() as conn:
        for table in ("sessions", "queries", "posterior_snapshots"):
            assert conn.execute(text(f"SELECT COUNT(*) FROM {table}")).scalar() == 0


def test_arrays_round_trip_bit_for_bit(engine):
    rng = np.random.default_rng(0)
    states = rng.standard_normal((2, 11, 2)) * 10.0 ** rng.integers(-300, 300, (2, 11, 2))
    Session = make_sessionmaker(engine)
    with Session.begin() as db:
        db.add(_session())
        db.flush()
        crud.add_query(db, "s1", 0, **(_arrays() | {"states": states.tolist()}))
    fresh = make_engine(str(engine.url))  # another engine: nothing cached in memory
    with make_sessionmaker(fresh)() as db:
        back = np.asarray(crud.latest_query(db, "s1").states)
    fresh.dispose()
    assert np.array_equal(back, states)


@pytest.mark.parametrize("url", ["not-a-url", "nonsense://host/db"])
def test_bad_url_is_named(url):
    with pytest.raises(ValueError, match=url):
        make_engine(url)

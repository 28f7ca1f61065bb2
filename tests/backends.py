"""The databases of the tests of sessions, answers, access and the API; tests/app and
tests/system import these fixtures into their conftests, each tier with its own modules.

Every test of a module that a tier's conftest lists runs twice, on a SQLite file and on a fresh
database of a real PostgreSQL server (:mod:`tests.postgres_support`, started once per run, or
once per worker process under pytest-xdist); :func:`tests.sessions_support.db_url` hands each
test its database. A test marked ``sqlite_only`` (it checks something of SQLite itself) runs
once.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from tests.postgres_support import PostgresServer
from tests.sessions_support import BACKEND_URLS

__all__ = ["backend", "both_backends", "own_postgres", "postgres"]


def both_backends(metafunc: pytest.Metafunc, modules: set[str]) -> None:
    """``pytest_generate_tests`` of a tier: the tests of ``modules`` (by module name) run on
    SQLite and on PostgreSQL."""
    if metafunc.module.__name__.rsplit(".", 1)[-1] in modules:
        metafunc.parametrize("backend", ["sqlite", "postgresql"], indirect=True)


def _postgres_server() -> Iterator[PostgresServer]:
    try:
        server = PostgresServer()
    except (FileNotFoundError, OSError) as exc:
        if os.environ.get("CI"):
            raise
        pytest.skip(f"no PostgreSQL server: {exc}")
    yield server
    server.stop()


@pytest.fixture(scope="session")
def postgres() -> Iterator[PostgresServer]:
    """One PostgreSQL server for the whole run (each test takes a fresh database of it)."""
    yield from _postgres_server()


@pytest.fixture()
def own_postgres() -> Iterator[PostgresServer]:
    """A PostgreSQL server of this test's own, for a test that restarts or stops it."""
    yield from _postgres_server()


@pytest.fixture(autouse=True)
def backend(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """``"sqlite"`` or ``"postgresql"``: the database of this test."""
    name = getattr(request, "param", "sqlite")
    if name == "postgresql":
        if request.node.get_closest_marker("sqlite_only"):
            pytest.skip("checks SQLite itself")
        tmp_path = request.getfixturevalue("tmp_path")
        BACKEND_URLS[tmp_path] = request.getfixturevalue("postgres").new_database()
        yield name
        BACKEND_URLS.pop(tmp_path, None)
    else:
        yield name

"""Test-wide fixtures: the tests of sessions, answers, access and the API run on both databases.

Every test of the modules in :data:`BOTH_BACKENDS` runs twice, on a SQLite file and on a fresh
database of a real PostgreSQL server (:mod:`tests.postgres_support`, started once per run);
``tests.sessions_support.db_url`` hands each test its database. A test marked ``sqlite_only``
(it checks something of SQLite itself) runs once.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import pytest

from tests.postgres_support import PostgresServer
from tests.sessions_support import BACKEND_URLS

#: modules whose tests run on SQLite and on PostgreSQL
BOTH_BACKENDS = {"test_api", "test_service", "test_access", "test_stops", "test_faults",
                 "test_db", "test_studies", "test_link_keys", "test_outcome_api"}


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "sqlite_only: checks SQLite itself; not run on PostgreSQL")


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    if metafunc.module.__name__.rsplit(".", 1)[-1] in BOTH_BACKENDS:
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


@pytest.fixture(scope="module")
def browser() -> Iterator[Any]:
    """Debian's chromium under Playwright, one per browser test module
    (``tests/browser_support.py``: the modules that use it skip without chromium)."""
    from playwright.sync_api import sync_playwright

    from tests.browser_support import CHROMIUM, LAUNCH_ARGS

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=LAUNCH_ARGS)
        yield b
        b.close()


@pytest.fixture()
def page(browser: Any) -> Iterator[Any]:
    """A fresh browser context (no cookies, no storage) and its page."""
    from tests.browser_support import VIEWPORT

    ctx = browser.new_context(viewport=VIEWPORT, accept_downloads=True)
    pg = ctx.new_page()
    yield pg
    ctx.close()

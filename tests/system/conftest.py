"""Real processes: ``tpq serve`` and ``tpq worker`` subprocesses, PostgreSQL servers the tests
restart, Debian's chromium, the CLI as a command, the deployment's files. The modules below run
on both databases (``tests/backends.py``); the browser tests share the fixtures here."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest

# backend: autouse, every test here; postgres: the server of the PostgreSQL runs; own_postgres:
# a server of a test's own
from tests.backends import backend, both_backends, own_postgres, postgres  # noqa: F401

#: modules whose tests run on SQLite and on PostgreSQL
BOTH_BACKENDS = {"test_stops", "test_faults"}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    both_backends(metafunc, BOTH_BACKENDS)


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

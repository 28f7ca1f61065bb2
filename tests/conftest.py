"""Test-wide: the marker every tier knows. Nothing of the web or database stack is imported here.

The tests come in tiers: ``tests/core`` (the science alone: nothing of the web or database stack
is imported, directly or through a conftest or a support module; ``tests/core/
test_architecture.py`` holds it), ``tests/app`` (the app and the database in this process:
TestClient, SQLite files, the service, the CLI's ``main``) and ``tests/system`` (real ``tpq
serve`` and ``tpq worker`` processes, PostgreSQL servers the tests restart, Debian's chromium,
the CLI as a command, the deployment's files). The database fixtures (``tests/backends.py``: a
PostgreSQL server, and the ``backend`` fixture that runs a module's tests on SQLite and on
PostgreSQL) are in the conftests of the tiers that need them.
"""

from __future__ import annotations

import pytest


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "sqlite_only: checks SQLite itself; not run on PostgreSQL")

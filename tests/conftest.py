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

#: the files that take longest, longest first (wall seconds of the whole suite:
#: pytest's ``--durations``, summed per file). scripts/test.sh hands whole files to its workers
#: in collection order (``--dist loadfile --no-loadscope-reorder``): these start first, so the
#: run does not end on one worker's long file while the other has nothing left.
LONG_FILES = (
    "tests/system/test_faults.py",
    "tests/system/test_browser.py",
    "tests/system/test_learner_conformance.py",
    "tests/core/test_posterior.py",
    "tests/system/test_stops.py",
    "tests/app/test_fuzz.py",
    "tests/system/test_sweeps.py",
    "tests/system/test_replicas.py",
    "tests/system/test_full_disk.py",
    "tests/app/test_gymnasium.py",
    "tests/system/test_browser_study.py",
    "tests/system/test_attacks.py",
    "tests/system/test_worker_outages.py",
    "tests/app/test_service.py",
    "tests/system/test_browser_panels.py",
    "tests/app/test_studies_predictive.py",
)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "sqlite_only: checks SQLite itself; not run on PostgreSQL")


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """:data:`LONG_FILES` first, longest first; every other file after them, in the order
    collected (the tiers in ``testpaths`` order)."""
    rank = {path: i for i, path in enumerate(LONG_FILES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))

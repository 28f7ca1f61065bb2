"""The app and the database in this process (TestClient, SQLite files, the service, the CLI's
``main``): the modules below run on both databases (``tests/backends.py``)."""

from __future__ import annotations

import pytest

# backend: autouse, every test here; postgres: the server of the PostgreSQL runs
from tests.backends import backend, both_backends, postgres  # noqa: F401

#: modules whose tests run on SQLite and on PostgreSQL
BOTH_BACKENDS = {"test_api", "test_service", "test_access", "test_db", "test_studies",
                 "test_link_keys", "test_outcome_api", "test_studies_predictive",
                 "test_studies_questionnaire", "test_studies_checks", "test_studies_panels"}


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    both_backends(metafunc, BOTH_BACKENDS)

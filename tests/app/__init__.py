"""The app and the database in this process: TestClient, SQLite files, the service, the CLI's
``main`` (``tests/conftest.py`` says what each tier holds)."""

"""Real processes: ``tpq serve`` and ``tpq worker`` subprocesses, PostgreSQL servers the tests
restart, Debian's chromium, the CLI as a command, the deployment's files."""

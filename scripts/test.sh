#!/usr/bin/env bash
# Installs everything the test suite needs (Python packages, Debian's chromium for the browser
# tests, Debian's postgresql for the tests on PostgreSQL) and runs the whole suite. Extra arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
if ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "scripts/test.sh: chromium is missing; install Debian's chromium package" >&2
  fi
fi
# the tests start a throwaway PostgreSQL server of their own (tests/postgres_support.py)
if ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
  else
    echo "scripts/test.sh: PostgreSQL is missing; install Debian's postgresql package" >&2
  fi
fi
# the worked example of a domain plugin (docs/domains.md), which tests/system/test_plugins.py uses
python -m pip install -q -e '.[test]' -e examples/tpq-line-world
exec python -m pytest "$@"

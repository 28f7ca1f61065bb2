#!/usr/bin/env bash
# Installs everything the test suite needs (Python packages, Debian's chromium for the browser
# tests, Debian's postgresql for the tests on PostgreSQL) and runs the whole suite, on three
# pytest-xdist worker processes (on two cores: a third of the time a worker waits on a server, a
# worker process, PostgreSQL or the browser, and the third fills it). Extra arguments go to
# pytest (a later -n wins: -n 0 runs the tests in this process; the quick tier keeps two).
#
# --quick: the quick tier instead: tests/core and tests/app on SQLite, less the tests marked
# slow or browser (README, "Layout"); neither chromium nor PostgreSQL is installed for it.
set -euo pipefail
cd "$(dirname "$0")/.."
quick=0
args=()
for arg in "$@"; do
  if [ "$arg" = --quick ]; then quick=1; else args+=("$arg"); fi
done
if [ "$quick" = 0 ] && ! command -v chromium >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq chromium >/dev/null
  else
    echo "scripts/test.sh: chromium is missing; install Debian's chromium package" >&2
  fi
fi
# the tests start a throwaway PostgreSQL server of their own (tests/postgres_support.py)
if [ "$quick" = 0 ] && ! ls /usr/lib/postgresql/*/bin/initdb >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq postgresql >/dev/null
  else
    echo "scripts/test.sh: PostgreSQL is missing; install Debian's postgresql package" >&2
  fi
fi
# compiled modules are kept (Python's default; __pycache__ is gitignored) even where the environment
# says not to write them: without them every pytest process rewrites the assertions of every test
# module and plugin module again (about 10 CPU-s of each worker's collection), and every `tpq serve`
# the tests start compiles the modules that have none
unset PYTHONDONTWRITEBYTECODE
# one BLAS thread per test process, as `tpq` itself sets (app/cli.py): three pytest workers on two
# cores with OpenBLAS's second thread each spinning doubled the CPU of the matrix-heavy tests
# (the MAP-score reference: 25 CPU-s at two threads, 12 at one, the same wall time alone)
export OPENBLAS_NUM_THREADS="${OPENBLAS_NUM_THREADS:-1}" OMP_NUM_THREADS="${OMP_NUM_THREADS:-1}" \
  MKL_NUM_THREADS="${MKL_NUM_THREADS:-1}"
# the worked example of a domain plugin (docs/domains.md), which tests/system/test_plugins.py uses
python -m pip install -q -e '.[test]' -e examples/tpq-line-world
if [ "$quick" = 1 ]; then
  exec python -m pytest -n 2 --dist loadfile --no-loadscope-reorder tests/core tests/app \
    -m "not slow and not browser" -k "not postgresql" ${args[@]+"${args[@]}"}
fi
exec python -m pytest -n 3 --dist loadfile --no-loadscope-reorder ${args[@]+"${args[@]}"}

"""House rules that a test can hold: core/ is pure science, so are its tests (tests/core: the tier
that runs without the web and database stack), and the code passes the linter."""

import ast
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
FORBIDDEN = {"app", "db", "fastapi", "starlette", "sqlalchemy", "alembic", "uvicorn", "viser"}


def _imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


def test_core_imports_neither_app_db_nor_web_or_viewer_layers():
    bad = {str(p.relative_to(ROOT)): sorted(_imports(p) & FORBIDDEN)
           for p in (ROOT / "core").rglob("*.py") if _imports(p) & FORBIDDEN}
    assert bad == {}


def test_core_does_no_file_or_network_io():
    io_names = {"open", "socket", "urllib", "requests", "httpx", "pathlib", "shutil", "sqlite3"}
    bad = {}
    for p in (ROOT / "core").rglob("*.py"):
        tree = ast.parse(p.read_text())
        calls = {n.func.id for n in ast.walk(tree)
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)}
        hits = (calls | _imports(p)) & io_names
        if hits:
            bad[str(p.relative_to(ROOT))] = sorted(hits)
    assert bad == {}


@pytest.mark.skipif(shutil.which("ruff") is None and
                    subprocess.run([sys.executable, "-m", "ruff", "--version"],
                                   capture_output=True).returncode != 0,
                    reason="ruff is not installed (it is in the test extras)")
def test_ruff_passes_with_the_project_configuration():
    proc = subprocess.run([sys.executable, "-m", "ruff", "check", "."], cwd=ROOT,
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


#: what the tests of tests/core may not import, directly or through a conftest or a support
#: module: they run without the web and database stack
TESTS = ROOT / "tests"
WEB_DB_STACK = FORBIDDEN | {"psycopg", "procrastinate", "httpx", "playwright"}


def _tests_module(name: str) -> Path | None:
    """The file of ``tests.x.y`` (a module or a package's ``__init__.py``), or ``None``."""
    base = ROOT.joinpath(*name.split("."))
    for p in (base.with_suffix(".py"), base / "__init__.py"):
        if p.is_file():
            return p
    return None


def _imported_modules(path: Path) -> set[str]:
    """Every module ``path`` imports, in full (``from tests import x`` counts ``tests.x``)."""
    names = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module)
            names |= {f"{node.module}.{a.name}" for a in node.names
                      if _tests_module(f"{node.module}.{a.name}")}
    return names


def test_the_core_tier_imports_nothing_of_the_web_or_database_stack():
    """tests/core, the conftests above it and every support module they import (followed through
    ``tests.*``), in any import, a function's own included."""
    todo = [*(TESTS / "core").rglob("*.py"), TESTS / "conftest.py", TESTS / "__init__.py"]
    seen: set[Path] = set()
    bad = {}
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        names = _imported_modules(p)
        if hits := {n.split(".")[0] for n in names} & WEB_DB_STACK:
            bad[str(p.relative_to(ROOT))] = sorted(hits)
        todo += [f for n in names if n.split(".")[0] == "tests" and (f := _tests_module(n))]
    assert TESTS / "tiny_domain.py" in seen  # the support modules are followed
    assert bad == {}


def test_the_core_tier_is_collected_with_the_web_and_database_stack_unimportable():
    """``pytest --collect-only tests/core`` in a fresh interpreter where importing any of the
    stack fails (as if it were not installed), and without pytest's plugins of other packages:
    every module and conftest of the tier loads."""
    code = ("import sys\n"
            f"for name in {sorted(WEB_DB_STACK)!r}:\n"
            "    sys.modules[name] = None\n"
            "import pytest\n"
            "sys.exit(pytest.main(['--collect-only', '-q', '-p', 'no:cacheprovider',"
            " '-o', 'addopts=', 'tests/core']))\n")
    env = {k: v for k, v in os.environ.items() if k != "PYTEST_ADDOPTS"}
    env["PYTEST_DISABLE_PLUGIN_AUTOLOAD"] = "1"
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          env=env, timeout=600)
    start = proc.stdout.find("= ERRORS =")
    errors = proc.stdout[start:] if start >= 0 else proc.stdout[-4000:]
    assert proc.returncode == 0, errors[-6000:] + proc.stderr[-2000:]
    assert proc.stdout.strip().splitlines()[-1].split()[1:3] == ["tests", "collected"], errors

"""House rules that a test can hold: core/ is pure science, and the code passes the linter."""

import ast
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

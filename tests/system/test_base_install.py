"""``pip install -e .`` has neither procrastinate nor psycopg (they come with ``[postgres]``):
the README's first command, ``tpq serve``, and the embedded learner must work without them. The
test suite has them installed, so a subprocess makes them unimportable first."""

from __future__ import annotations

import subprocess
import sys
import textwrap
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

_WITHOUT_EXTRAS = """
import sys
sys.modules["procrastinate"] = None  # import procrastinate -> ImportError, as when not installed
sys.modules["psycopg"] = None
"""


def _run(code: str, tmp_path: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", _WITHOUT_EXTRAS + textwrap.dedent(code)],
                          capture_output=True, text=True, timeout=600, cwd=ROOT,
                          env={"PATH": "/usr/bin:/bin", "TPQ_DATA_DIR": str(tmp_path)})


def test_the_commands_and_the_embedded_server_work_without_the_postgres_extra(tmp_path):
    done = _run(f"""
        from app.cli import main
        for command in (["serve", "--help"], ["worker", "--help"], ["experiment", "--help"]):
            try:
                main(command)
            except SystemExit as exc:
                assert exc.code == 0, command
        # the embedded server, a session answered by the automated expert, on SQLite
        assert main(["run", "--domain", "mountain_car", "--selector", "qbd", "--queries", "2",
                     "--seed", "0", "--db", "sqlite:///{tmp_path}/run.sqlite3",
                     "--set", "n_particles=8"]) == 0
        from fastapi.testclient import TestClient
        from app.main import create_app
        from app.settings import Settings
        app = create_app(Settings(data_dir="{tmp_path}",
                                  database_url="sqlite:///{tmp_path}/serve.sqlite3"))
        with TestClient(app) as c:
            assert c.get("/api/v1/health").json()["status"] == "ok"
            r = c.post("/api/v1/sessions", json={{"domain": "cart_pole", "max_queries": 1}})
            assert r.status_code == 201, r.text
        import sys
        assert "procrastinate" not in [m for m in sys.modules if sys.modules[m] is not None]
        print("fine")
    """, tmp_path)
    assert done.returncode == 0 and "fine" in done.stdout, done.stdout[-2000:] + done.stderr[-4000:]

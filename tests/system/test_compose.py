"""docker-compose.yml without a Docker engine: every command it runs parses with tpq's own CLI,
every TPQ_ variable it sets is one tpq reads, the services wire together (the database URL's
host is the database service, which is healthy before the others start), and the image it
builds installs the PostgreSQL driver and the job queue."""

from __future__ import annotations

import re
from pathlib import Path

import pytest
import yaml

from app.api.deps import MAX_WAIT_S
from app.cli import build_parser
from app.settings import DEFAULT_PORT

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
#: every TPQ_ variable the code reads
READ_BY_TPQ = set(re.findall(r"TPQ_[A-Z_]+", "".join(
    p.read_text() for p in (ROOT / "app").rglob("*.py"))))


def _tpq_services() -> list[str]:
    return [name for name, s in SERVICES.items() if s.get("build") == "."]


def _uvicorn_reads(variable: str) -> bool:
    import uvicorn.config

    return variable in Path(uvicorn.config.__file__).read_text()


def test_the_services_are_the_database_api_replicas_a_proxy_and_workers():
    assert set(SERVICES) == {"db", "web", "proxy", "worker"}
    assert SERVICES["db"]["image"].startswith("postgres:")
    assert SERVICES["proxy"]["image"].startswith("nginx:")
    assert sorted(_tpq_services()) == ["web", "worker"]
    assert SERVICES["worker"]["deploy"]["replicas"] >= 2
    assert SERVICES["web"]["deploy"]["replicas"] >= 2
    # replicas run no learner: their work goes to the workers through the database
    assert build_parser().parse_args(SERVICES["web"]["command"][1:]).no_workers


@pytest.mark.parametrize("service", ["web", "worker"])
def test_each_command_is_one_the_tpq_cli_accepts(service):
    command = SERVICES[service]["command"]
    assert command[0] == "tpq"
    args = build_parser().parse_args(command[1:])
    assert args.command == {"web": "serve", "worker": "worker"}[service]


@pytest.mark.parametrize("service", ["web", "worker"])
def test_every_variable_set_is_read_and_the_database_is_the_db_service(service):
    env = SERVICES[service]["environment"]
    others = {v for v in set(env) - READ_BY_TPQ if not _uvicorn_reads(v)}
    assert not others, others
    url = env["TPQ_DATABASE_URL"]
    assert url.startswith("postgresql+psycopg://") and "@db/" in url
    assert SERVICES[service]["depends_on"]["db"]["condition"] == "service_healthy"
    assert "pg_isready" in " ".join(SERVICES["db"]["healthcheck"]["test"])


def test_the_proxy_spreads_requests_over_the_replicas_on_loopback_only():
    args = build_parser().parse_args(SERVICES["web"]["command"][1:])
    assert args.port == DEFAULT_PORT and "ports" not in SERVICES["web"]
    assert SERVICES["proxy"]["ports"] == [f"127.0.0.1:{DEFAULT_PORT}:{DEFAULT_PORT}"]
    nginx = COMPOSE["configs"][SERVICES["proxy"]["configs"][0]["source"]]["content"]
    upstream = re.search(r"upstream (\w+) \{\s*server ([\w.]+):(\d+);", nginx)
    assert upstream and upstream.group(2) == "web" and int(upstream.group(3)) == args.port
    assert f"proxy_pass http://{upstream.group(1)};" in nginx
    # a long poll of the next query outlives neither the proxy's read timeout
    timeout = int(re.search(r"proxy_read_timeout (\d+)s;", nginx).group(1))
    assert timeout > MAX_WAIT_S
    # compose's escape for nginx's own variables
    assert "$$host" in nginx and "$host" not in nginx.replace("$$", "")


def test_secrets_come_from_the_environment_and_are_required():
    text = (ROOT / "docker-compose.yml").read_text()
    for name in ("TPQ_DB_PASSWORD", "TPQ_ADMIN_TOKEN"):
        assert f"${{{name}:?" in text  # compose refuses to start without it
    assert "POSTGRES_PASSWORD: ${TPQ_DB_PASSWORD:?" in text


def test_the_image_installs_the_postgres_extra_the_workers_need():
    import tomllib

    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"][
        "optional-dependencies"]["postgres"]
    assert any(e.startswith("psycopg") for e in extras)
    assert any(e.startswith("procrastinate") for e in extras)
    assert "pip install --no-cache-dir -e '.[postgres]'" in (ROOT / "Dockerfile").read_text()

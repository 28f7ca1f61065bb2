"""The one settings object of the web app and the CLI, read from the environment.

- ``TPQ_DATA_DIR``: folder of the default SQLite file (default ``./data``)
- ``TPQ_DATABASE_URL``: any SQLAlchemy URL (default ``sqlite:///<data dir>/tpq.sqlite3``)
- ``TPQ_ADMIN_TOKEN``: the bearer token that lists, exports and deletes every session (unset: no
  admin, listing is refused)
- ``TPQ_CORS_ORIGINS``: comma-separated origins allowed to call the API from a browser page of
  another origin (unset: none, no CORS headers are sent)
- ``TPQ_MAX_BODY_BYTES``: the largest request body accepted (default 64 KiB; larger ones get 413)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from db.engine import default_url

__all__ = ["Settings", "DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_MAX_BODY_BYTES"]

#: ``tpq serve`` listens on the loopback interface only unless told otherwise
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
#: request bodies are tiny JSON objects (an answer, a session's settings)
DEFAULT_MAX_BODY_BYTES = 64 * 1024


@dataclass(frozen=True)
class Settings:
    data_dir: Path = Path("data")
    database_url: str = ""
    #: run the background learning worker (off only in tests of the storage alone)
    run_worker: bool = True
    #: continue every unfinished session at start-up
    resume: bool = True
    #: worker processes for the learner's computations (0: in the learner thread). Processes keep
    #: the numerical work from competing with the request threads for the interpreter lock and
    #: compute the two speculative branches side by side.
    compute_workers: int = 0
    #: lists, exports and deletes every session; ``None``: nobody can list sessions
    admin_token: str | None = None
    #: origins allowed cross-origin requests (empty: CORS closed, no CORS headers)
    cors_origins: tuple[str, ...] = ()
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES

    def __post_init__(self) -> None:
        if not self.database_url:
            object.__setattr__(self, "database_url", default_url(self.data_dir))
        if self.admin_token is not None and len(self.admin_token) < 16:
            # a short admin token could be guessed; refuse it rather than serve with it
            raise ValueError(
                f"the admin token (TPQ_ADMIN_TOKEN) must have at least 16 characters, "
                f"got {len(self.admin_token)}"
            )
        if self.max_body_bytes < 1024:
            raise ValueError(f"max_body_bytes must be >= 1024, got {self.max_body_bytes}")

    @classmethod
    def from_env(
        cls, *, data_dir: str | Path | None = None, database_url: str | None = None, **flags: Any
    ) -> Settings:
        """Settings from ``TPQ_*`` variables; arguments that are not ``None`` win over them."""
        data = Path(data_dir if data_dir is not None else os.environ.get("TPQ_DATA_DIR", "data"))
        url = database_url or os.environ.get("TPQ_DATABASE_URL", "")
        env = os.environ
        if "admin_token" not in flags and env.get("TPQ_ADMIN_TOKEN"):
            flags["admin_token"] = env["TPQ_ADMIN_TOKEN"]
        if "cors_origins" not in flags and env.get("TPQ_CORS_ORIGINS"):
            flags["cors_origins"] = tuple(
                o.strip() for o in env["TPQ_CORS_ORIGINS"].split(",") if o.strip()
            )
        if "max_body_bytes" not in flags and env.get("TPQ_MAX_BODY_BYTES"):
            raw = env["TPQ_MAX_BODY_BYTES"]
            try:
                flags["max_body_bytes"] = int(raw)
            except ValueError:
                raise ValueError(f"TPQ_MAX_BODY_BYTES must be an integer, got {raw!r}") from None
        return cls(data_dir=data, database_url=url, **flags)

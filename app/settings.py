"""The one settings object of the web app and the CLI, read from the environment.

- ``TPQ_DATA_DIR``: folder of the default SQLite file (default ``./data``)
- ``TPQ_DATABASE_URL``: any SQLAlchemy URL (default ``sqlite:///<data dir>/tpq.sqlite3``)
- ``TPQ_ADMIN_TOKEN``: the bearer token that lists, exports and deletes every session (unset: no
  admin, listing is refused)
- ``TPQ_NO_WORKERS``: ``1`` runs no learner in this process (``tpq serve --no-workers``): its work
  goes to ``tpq worker`` processes through the PostgreSQL database (``docs/deploy.md``)
- ``TPQ_CORS_ORIGINS``: comma-separated origins allowed to call the API from a browser page of
  another origin (unset: none, no CORS headers are sent)
- ``TPQ_MAX_BODY_BYTES``: the largest request body accepted (default 64 KiB; larger ones get 413)
- ``TPQ_MAX_ACTIVE_SESSIONS``: no new session while this many sessions are active (default 1000;
  ``0``: no cap); a refused creation gets 429 with ``Retry-After``
- ``TPQ_SESSION_RATE``, ``TPQ_SESSION_BURST``: new sessions one client address may create, per
  minute on average and at once (a token bucket; defaults 30 and 30; a rate of ``0``: no limit);
  beyond them 429 with ``Retry-After`` (:mod:`app.api.ratelimit`)
- ``TPQ_LINK_SECRET``: the secrets that sign replay links, comma-separated hex of at least 32
  bytes each, the first signing (unset: the keys in the database, made at the first start and
  rotated with ``tpq secrets rotate``; :mod:`app.replay.signing`)
- ``TPQ_JOIN_RATE``, ``TPQ_JOIN_BURST``: requests of studies' join links one client address may
  make, per minute on average and at once (defaults 20 and 40: a lab's participants share an
  address; a rate of ``0``: no limit); beyond them the join page is a 429 with ``Retry-After``
- ``TPQ_STUDY_JOIN_RATE``, ``TPQ_STUDY_JOIN_BURST``: new participants one study takes from all
  addresses together, per minute on average and at once (defaults 120 and 120; ``0``: no limit)
- ``TPQ_JOIN_EXPIRE_S``: a participant who has not begun the tasks this many seconds after
  joining is ``expired`` and their place in the condition freed (default 7200; ``0``: never)
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from db.engine import default_url

__all__ = ["Settings", "DEFAULT_HOST", "DEFAULT_PORT", "DEFAULT_MAX_BODY_BYTES",
           "DEFAULT_MAX_ACTIVE_SESSIONS", "DEFAULT_SESSION_RATE", "DEFAULT_SESSION_BURST",
           "DEFAULT_JOIN_RATE", "DEFAULT_JOIN_BURST", "DEFAULT_STUDY_JOIN_RATE",
           "DEFAULT_STUDY_JOIN_BURST", "DEFAULT_JOIN_EXPIRE_S"]

#: ``tpq serve`` listens on the loopback interface only unless told otherwise
DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8000
#: request bodies are tiny JSON objects (an answer, a session's settings)
DEFAULT_MAX_BODY_BYTES = 64 * 1024
#: sessions active at once: each waits for its expert and keeps a little learner state
DEFAULT_MAX_ACTIVE_SESSIONS = 1000
#: new sessions per client address: a person starts a few; the load test starts 20 at once
DEFAULT_SESSION_RATE = 30.0  # a minute, on average
DEFAULT_SESSION_BURST = 30  # at once
#: join-link requests per client address: a lab's participants may share one address
DEFAULT_JOIN_RATE = 20.0  # a minute, on average
DEFAULT_JOIN_BURST = 40  # at once
#: new participants per study, from every address: a panel's launch brings many at once
DEFAULT_STUDY_JOIN_RATE = 120.0  # a minute, on average
DEFAULT_STUDY_JOIN_BURST = 120  # at once
#: a participant who joined and has not begun the tasks after this long gives up their place
DEFAULT_JOIN_EXPIRE_S = 7200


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
    #: no learner in this process: its work goes as jobs to ``tpq worker`` processes through
    #: the (PostgreSQL) database (``tpq serve --no-workers``; ``TPQ_NO_WORKERS=1``)
    learner_jobs: bool = False
    #: lists, exports and deletes every session; ``None``: nobody can list sessions
    admin_token: str | None = None
    #: origins allowed cross-origin requests (empty: CORS closed, no CORS headers)
    cors_origins: tuple[str, ...] = ()
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES
    #: no new session while this many are active (0: no cap)
    max_active_sessions: int = DEFAULT_MAX_ACTIVE_SESSIONS
    #: new sessions per client address and minute (0: no limit), and how many at once
    session_rate: float = DEFAULT_SESSION_RATE
    session_burst: int = DEFAULT_SESSION_BURST
    #: the secrets that sign replay links, the first signing (empty: the database's keys)
    link_secrets: tuple[bytes, ...] = dataclasses.field(default=(), repr=False)
    #: join-link requests per client address and minute (0: no limit), and how many at once
    join_rate: float = DEFAULT_JOIN_RATE
    join_burst: int = DEFAULT_JOIN_BURST
    #: new participants per study and minute (0: no limit), and how many at once
    study_join_rate: float = DEFAULT_STUDY_JOIN_RATE
    study_join_burst: int = DEFAULT_STUDY_JOIN_BURST
    #: seconds after joining within which a participant must begin the tasks (0: no limit)
    join_expire_s: int = DEFAULT_JOIN_EXPIRE_S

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
        if self.max_active_sessions < 0:
            raise ValueError(f"max_active_sessions must be >= 0, got {self.max_active_sessions}")
        if not self.session_rate >= 0 or self.session_rate == float("inf"):
            raise ValueError(f"session_rate must be a finite number >= 0, got {self.session_rate}")
        if self.learner_jobs and not self.database_url.startswith("postgresql"):
            raise ValueError("an API process without a learner (--no-workers) needs the "
                             "PostgreSQL database its workers read, got "
                             f"{self.database_url.split('://')[0]}://...")
        if any(len(s) < 32 for s in self.link_secrets):
            raise ValueError("every link secret (TPQ_LINK_SECRET) must have at least 32 bytes")
        if self.session_burst < 1:
            raise ValueError(f"session_burst must be >= 1, got {self.session_burst}")
        for name in ("join_rate", "study_join_rate"):
            rate = getattr(self, name)
            if not rate >= 0 or rate == float("inf"):
                raise ValueError(f"{name} must be a finite number >= 0, got {rate}")
        for name in ("join_burst", "study_join_burst"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.join_expire_s < 0:
            raise ValueError(f"join_expire_s must be >= 0, got {self.join_expire_s}")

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
        if "learner_jobs" not in flags and env.get("TPQ_NO_WORKERS", "") not in ("", "0"):
            flags["learner_jobs"] = True
        if "cors_origins" not in flags and env.get("TPQ_CORS_ORIGINS"):
            flags["cors_origins"] = tuple(
                o.strip() for o in env["TPQ_CORS_ORIGINS"].split(",") if o.strip()
            )
        if "link_secrets" not in flags and env.get("TPQ_LINK_SECRET", "").strip():
            from app.replay.signing import parse_secrets

            flags["link_secrets"] = parse_secrets(env["TPQ_LINK_SECRET"])
        for field, var, kind in (("max_body_bytes", "TPQ_MAX_BODY_BYTES", int),
                                 ("max_active_sessions", "TPQ_MAX_ACTIVE_SESSIONS", int),
                                 ("session_rate", "TPQ_SESSION_RATE", float),
                                 ("session_burst", "TPQ_SESSION_BURST", int),
                                 ("join_rate", "TPQ_JOIN_RATE", float),
                                 ("join_burst", "TPQ_JOIN_BURST", int),
                                 ("study_join_rate", "TPQ_STUDY_JOIN_RATE", float),
                                 ("study_join_burst", "TPQ_STUDY_JOIN_BURST", int),
                                 ("join_expire_s", "TPQ_JOIN_EXPIRE_S", int)):
            if field not in flags and env.get(var):
                try:
                    flags[field] = kind(env[var])
                except ValueError:
                    raise ValueError(
                        f"{var} must be {'an integer' if kind is int else 'a number'}, "
                        f"got {env[var]!r}"
                    ) from None
        return cls(data_dir=data, database_url=url, **flags)

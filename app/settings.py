"""The one settings object of the web app and the CLI, read from the environment.

- ``TPQ_DATA_DIR``: folder of the default SQLite file (default ``./data``)
- ``TPQ_DATABASE_URL``: any SQLAlchemy URL (default ``sqlite:///<data dir>/tpq.sqlite3``)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from db.engine import default_url

__all__ = ["Settings"]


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

    def __post_init__(self) -> None:
        if not self.database_url:
            object.__setattr__(self, "database_url", default_url(self.data_dir))

    @classmethod
    def from_env(
        cls, *, data_dir: str | Path | None = None, database_url: str | None = None, **flags: Any
    ) -> Settings:
        """Settings from ``TPQ_*`` variables; arguments that are not ``None`` win over them."""
        data = Path(data_dir if data_dir is not None else os.environ.get("TPQ_DATA_DIR", "data"))
        url = database_url or os.environ.get("TPQ_DATABASE_URL", "")
        return cls(data_dir=data, database_url=url, **flags)

"""Query helpers over :class:`~db.models.LinkKeyRow`, the secrets that sign replay links.

As in :mod:`db.crud`: every helper takes an open session and never commits. Which key signs and
which still verify is :mod:`app.replay.signing`'s business.
"""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy import delete, select, text
from sqlalchemy.orm import Session

from db.models import LinkKeyRow

__all__ = ["LINK_KEYS_LOCK", "lock_link_keys", "list_link_keys", "add_link_key",
           "delete_link_keys"]

#: PostgreSQL advisory lock key held while the keys are changed ("tpqk")
LINK_KEYS_LOCK = 0x7470_716B


def lock_link_keys(db: Session) -> None:
    """Take turns with other processes changing the keys until this transaction ends
    (PostgreSQL: a transaction advisory lock; SQLite's write transactions are serialised)."""
    if db.get_bind().dialect.name == "postgresql":
        db.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": LINK_KEYS_LOCK})


def list_link_keys(db: Session) -> Sequence[LinkKeyRow]:
    """Every key, newest first."""
    return db.scalars(select(LinkKeyRow).order_by(LinkKeyRow.id.desc())).all()


def add_link_key(db: Session, secret: bytes) -> LinkKeyRow:
    row = LinkKeyRow(secret=secret)
    db.add(row)
    db.flush()
    return row


def delete_link_keys(db: Session, ids: Sequence[int]) -> None:
    if ids:
        db.execute(delete(LinkKeyRow).where(LinkKeyRow.id.in_(list(ids))))

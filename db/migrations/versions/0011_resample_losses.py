"""speculations: the computations of a resample that never ended (its worker died)

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-24 22:30:00.000000

``computing`` is true from the moment a worker begins computing the resample until it writes
the result or the error; a computation that finds it still true comes after one that never
ended, and adds one to ``lost``. The job backend fails a session whose resample took down as
many workers as the embedded backend allows (``app.learner.decide.MAX_WORKER_LOSSES``).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("computing", sa.Boolean(), nullable=False,
                                      server_default=sa.false()))
        batch_op.add_column(sa.Column("lost", sa.Integer(), nullable=False, server_default="0"))


def downgrade() -> None:
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.drop_column("lost")
        batch_op.drop_column("computing")

"""speculations: also the job backend's resamples after an answer, running, done or failed

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-24 19:30:00.000000

A row is a resample computed outside the step that writes it: a speculation of "A" or "B", or
a slow resample after any answer (``equal``, ``skip`` too, and ``""`` for posterior 0).
``posterior`` is ``NULL`` while it runs or once it failed; ``error`` holds what it raised and
``failures`` how many times.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.add_column(sa.Column("error", sa.Text(), nullable=True))
        batch_op.add_column(sa.Column("failures", sa.Integer(), nullable=False,
                                      server_default="0"))
        batch_op.alter_column("posterior", existing_type=sa.JSON(), nullable=True)
        batch_op.drop_constraint(op.f("ck_speculations_choice"), type_="check")
        batch_op.create_check_constraint("choice", "choice IN ('', 'A', 'B', 'equal', 'skip')")


def downgrade() -> None:
    op.execute("DELETE FROM speculations WHERE posterior IS NULL OR choice NOT IN ('A', 'B')")
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_speculations_choice"), type_="check")
        batch_op.create_check_constraint("choice", "choice IN ('A', 'B')")
        batch_op.alter_column("posterior", existing_type=sa.JSON(), nullable=False)
        batch_op.drop_column("failures")
        batch_op.drop_column("error")

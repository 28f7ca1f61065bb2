"""speculations: posteriors and queries a worker prepared for an answer before it was given

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-16 19:50:06.962029
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "speculations",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("n_answers", sa.Integer(), nullable=False),
        sa.Column("choice", sa.String(length=8), nullable=False),
        sa.Column("posterior", sa.JSON(), nullable=False),
        sa.Column("query", sa.JSON(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("choice IN ('A', 'B')", name=op.f("ck_speculations_choice")),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_speculations_session_id_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_speculations")),
        sa.UniqueConstraint(
            "session_id", "n_answers", "choice", name=op.f("uq_speculations_session_id")
        ),
    )
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_speculations_session_id"), ["session_id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("speculations", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_speculations_session_id"))

    op.drop_table("speculations")

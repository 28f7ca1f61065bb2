"""Initial schema: sessions, queries, responses, posterior snapshots.

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-14 03:33:17.066240
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "sessions",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("domain", sa.String(length=64), nullable=False),
        sa.Column("selector", sa.String(length=16), nullable=False),
        sa.Column("settings", sa.JSON(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("expert", sa.String(length=16), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("error", sa.Text(), nullable=True),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("max_queries", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("finished_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint("expert IN ('human', 'automated')", name=op.f("ck_sessions_expert")),
        sa.CheckConstraint(
            "status IN ('active', 'finished', 'failed')", name=op.f("ck_sessions_status")
        ),
        sa.CheckConstraint("max_queries >= 1", name=op.f("ck_sessions_max_queries")),
        sa.CheckConstraint("seed >= 0", name=op.f("ck_sessions_seed")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sessions")),
    )
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_sessions_status"), ["status"], unique=False)

    op.create_table(
        "posterior_snapshots",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("n_answers", sa.Integer(), nullable=False),
        sa.Column("map_theta", sa.JSON(), nullable=False),
        sa.Column("acceptance", sa.Float(), nullable=False),
        sa.Column("ess", sa.Float(), nullable=False),
        sa.Column("seconds", sa.Float(), nullable=False),
        sa.Column("estimated_return", sa.Float(), nullable=True),
        sa.Column("return_std", sa.Float(), nullable=True),
        sa.Column("posterior", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_posterior_snapshots_session_id_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_posterior_snapshots")),
        sa.UniqueConstraint(
            "session_id", "n_answers", name=op.f("uq_posterior_snapshots_session_id")
        ),
    )
    with op.batch_alter_table("posterior_snapshots", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_posterior_snapshots_session_id"), ["session_id"], unique=False
        )

    op.create_table(
        "queries",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("start_state", sa.JSON(), nullable=False),
        sa.Column("states", sa.JSON(), nullable=False),
        sa.Column("actions", sa.JSON(), nullable=False),
        sa.Column("thetas", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_queries_session_id_sessions"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_queries")),
        sa.UniqueConstraint("session_id", "index", name=op.f("uq_queries_session_id")),
    )
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_queries_session_id"), ["session_id"], unique=False)

    op.create_table(
        "responses",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("query_id", sa.Integer(), nullable=False),
        sa.Column("choice", sa.String(length=8), nullable=False),
        sa.Column("response_ms", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "choice IN ('A', 'B', 'equal', 'skip')", name=op.f("ck_responses_choice")
        ),
        sa.CheckConstraint("response_ms >= 0", name=op.f("ck_responses_response_ms")),
        sa.ForeignKeyConstraint(
            ["query_id"],
            ["queries.id"],
            name=op.f("fk_responses_query_id_queries"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_responses")),
        sa.UniqueConstraint("query_id", name=op.f("uq_responses_query_id")),
    )


def downgrade() -> None:
    op.drop_table("responses")
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_queries_session_id"))

    op.drop_table("queries")
    with op.batch_alter_table("posterior_snapshots", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_posterior_snapshots_session_id"))

    op.drop_table("posterior_snapshots")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_sessions_status"))

    op.drop_table("sessions")

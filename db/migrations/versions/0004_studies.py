"""studies, their participants and the trials (practice pairs, attention checks) outside the learning.

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-16 16:44:41.389716
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "studies",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("domain", sa.String(length=64), nullable=False),
        sa.Column("conditions", sa.JSON(), nullable=False),
        sa.Column("participants_per_condition", sa.Integer(), nullable=False),
        sa.Column("max_queries", sa.Integer(), nullable=False),
        sa.Column("instructions", sa.Text(), nullable=False),
        sa.Column("consent", sa.Text(), nullable=False),
        sa.Column("practice_queries", sa.Integer(), nullable=False),
        sa.Column("check_rate", sa.Float(), nullable=False),
        sa.Column("seed", sa.BigInteger(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("min_check_pass", sa.Float(), nullable=False),
        sa.Column("completion_url", sa.Text(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("closed_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "status IN ('open', 'paused', 'closed')", name=op.f("ck_studies_status")
        ),
        sa.CheckConstraint(
            "check_rate >= 0 AND check_rate <= 1", name=op.f("ck_studies_check_rate")
        ),
        sa.CheckConstraint("max_queries >= 1", name=op.f("ck_studies_max_queries")),
        sa.CheckConstraint(
            "participants_per_condition >= 1", name=op.f("ck_studies_participants_per_condition")
        ),
        sa.CheckConstraint("practice_queries >= 0", name=op.f("ck_studies_practice_queries")),
        sa.CheckConstraint("seed >= 0", name=op.f("ck_studies_seed")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_studies")),
    )
    op.create_table(
        "participants",
        sa.Column("id", sa.String(length=32), nullable=False),
        sa.Column("study_id", sa.String(length=32), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("external_id", sa.String(length=128), nullable=True),
        sa.Column("panel", sa.JSON(), nullable=False),
        sa.Column("condition", sa.Integer(), nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column("stage", sa.String(length=16), nullable=False),
        sa.Column("check_after", sa.JSON(), nullable=False),
        sa.Column("trials_ready", sa.Boolean(), nullable=False),
        sa.Column("completion_code", sa.String(length=32), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("consented_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("completed_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "stage IN ('consent', 'instructions', 'tasks', 'complete', 'declined')",
            name=op.f("ck_participants_stage"),
        ),
        sa.CheckConstraint("condition >= 0", name=op.f("ck_participants_condition")),
        sa.ForeignKeyConstraint(
            ["session_id"],
            ["sessions.id"],
            name=op.f("fk_participants_session_id_sessions"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["study_id"],
            ["studies.id"],
            name=op.f("fk_participants_study_id_studies"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_participants")),
        sa.UniqueConstraint("session_id", name=op.f("uq_participants_session_id")),
        sa.UniqueConstraint("study_id", "external_id", name="uq_participants_external_id"),
        sa.UniqueConstraint("study_id", "number", name="uq_participants_number"),
    )
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_participants_study_id"), ["study_id"], unique=False)

    op.create_table(
        "trials",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("participant_id", sa.String(length=32), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("kind", sa.String(length=24), nullable=False),
        sa.Column("after_answers", sa.Integer(), nullable=True),
        sa.Column("expected", sa.String(length=8), nullable=True),
        sa.Column("start_state", sa.JSON(), nullable=False),
        sa.Column("states", sa.JSON(), nullable=False),
        sa.Column("actions", sa.JSON(), nullable=False),
        sa.Column("thetas", sa.JSON(), nullable=False),
        sa.Column("choice", sa.String(length=8), nullable=True),
        sa.Column("response_ms", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("answered_at", sa.DateTime(timezone=True), nullable=True),
        sa.CheckConstraint(
            "choice IS NULL OR choice IN ('A', 'B', 'equal', 'skip')", name=op.f("ck_trials_choice")
        ),
        sa.CheckConstraint(
            "kind IN ('practice', 'target_vs_uniform', 'identical')", name=op.f("ck_trials_kind")
        ),
        sa.CheckConstraint(
            "response_ms IS NULL OR response_ms >= 0", name=op.f("ck_trials_response_ms")
        ),
        sa.ForeignKeyConstraint(
            ["participant_id"],
            ["participants.id"],
            name=op.f("fk_trials_participant_id_participants"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_trials")),
        sa.UniqueConstraint("participant_id", "number", name=op.f("uq_trials_participant_id")),
    )
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_trials_participant_id"), ["participant_id"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_trials_participant_id"))

    op.drop_table("trials")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_participants_study_id"))

    op.drop_table("participants")
    op.drop_table("studies")

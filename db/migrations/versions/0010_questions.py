"""studies: questionnaires, a minimum viewing time, screening out by the checks; the learner's
predictive probability of each answer; how each step was answered; instructed-response checks

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-24 22:00:00.000000

``studies.questions`` (``NULL``: none), ``min_view_s``, ``check_kinds`` (``NULL``: the
domain's default), ``screen_out`` (the participant stage ``screened_out`` came with 0009); the
trial kinds ``instructed`` and ``calibration`` (``studies.calibration_pairs``: the
shared pairs every participant answers). New tables: ``predictions`` (the posterior
predictive P(A) of each answered learning query, kept once computed), ``questionnaires`` (a
participant's answers, one row per questionnaire) and ``answer_views`` (per step: each run
played to its end, replays, time with the tab hidden).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_KINDS = "('practice', 'target_vs_uniform', 'identical')"
_KINDS_NOW = "('practice', 'target_vs_uniform', 'identical', 'instructed', 'calibration')"


def upgrade() -> None:
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("questions", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("min_view_s", sa.Float(), nullable=True))
        batch_op.add_column(sa.Column("check_kinds", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("calibration_pairs", sa.Integer(), nullable=False,
                                      server_default="0"))
        batch_op.add_column(sa.Column("screen_out", sa.Boolean(), nullable=False,
                                      server_default=sa.false()))
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_trials_kind"), type_="check")
        batch_op.create_check_constraint("kind", f"kind IN {_KINDS_NOW}")
    op.create_table(
        "predictions",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("session_id", sa.String(length=32), nullable=False),
        sa.Column("query_index", sa.Integer(), nullable=False),
        sa.Column("p_a", sa.Float(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("p_a >= 0 AND p_a <= 1", name=op.f("ck_predictions_p_a")),
        sa.ForeignKeyConstraint(["session_id"], ["sessions.id"], ondelete="CASCADE",
                                name=op.f("fk_predictions_session_id_sessions")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_predictions")),
        sa.UniqueConstraint("session_id", "query_index", name=op.f("uq_predictions_session_id")),
    )
    op.create_index(op.f("ix_predictions_session_id"), "predictions", ["session_id"])
    op.create_table(
        "questionnaires",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("participant_id", sa.String(length=32), nullable=False),
        sa.Column("part", sa.String(length=8), nullable=False),
        sa.Column("answers", sa.JSON(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("part IN ('before', 'after')", name=op.f("ck_questionnaires_part")),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE",
                                name=op.f("fk_questionnaires_participant_id_participants")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_questionnaires")),
        sa.UniqueConstraint("participant_id", "part",
                            name=op.f("uq_questionnaires_participant_id")),
    )
    op.create_index(op.f("ix_questionnaires_participant_id"), "questionnaires",
                    ["participant_id"])
    op.create_table(
        "answer_views",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("participant_id", sa.String(length=32), nullable=False),
        sa.Column("step", sa.Integer(), nullable=False),
        sa.Column("played_a", sa.Boolean(), nullable=True),
        sa.Column("played_b", sa.Boolean(), nullable=True),
        sa.Column("replays", sa.Integer(), nullable=True),
        sa.Column("hidden_ms", sa.Integer(), nullable=True),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("replays IS NULL OR replays >= 0", name=op.f("ck_answer_views_replays")),
        sa.CheckConstraint("hidden_ms IS NULL OR hidden_ms >= 0",
                           name=op.f("ck_answer_views_hidden_ms")),
        sa.ForeignKeyConstraint(["participant_id"], ["participants.id"], ondelete="CASCADE",
                                name=op.f("fk_answer_views_participant_id_participants")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_answer_views")),
        sa.UniqueConstraint("participant_id", "step", name=op.f("uq_answer_views_participant_id")),
    )
    op.create_index(op.f("ix_answer_views_participant_id"), "answer_views", ["participant_id"])


def downgrade() -> None:
    op.drop_table("answer_views")
    op.drop_table("questionnaires")
    op.drop_table("predictions")
    op.execute("DELETE FROM trials WHERE kind IN ('instructed', 'calibration')")
    with op.batch_alter_table("trials", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_trials_kind"), type_="check")
        batch_op.create_check_constraint("kind", f"kind IN {_KINDS}")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_column("screen_out")
        batch_op.drop_column("calibration_pairs")
        batch_op.drop_column("check_kinds")
        batch_op.drop_column("min_view_s")
        batch_op.drop_column("questions")

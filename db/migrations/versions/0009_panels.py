"""studies on panels: completion codes per outcome, origins that may frame the participant
pages, a time limit and an inactivity limit; participants: their last step forward, when their
path ended, the stages "timed_out", "returned" and "screened_out"; sessions: "stopped";
deletions: the log of participants' data deleted at their request.

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-24 21:40:00.000000

A participant who timed out or was returned gives their place in the condition back, and
their learning session is ``stopped`` (it no longer counts as active). Existing studies get no
codes, no framing origins and no limits: they behave as before.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_STAGES = "('consent', 'instructions', 'tasks', 'complete', 'declined', 'expired')"
_STAGES_NOW = ("('consent', 'instructions', 'tasks', 'complete', 'declined', 'expired', "
               "'timed_out', 'returned', 'screened_out')")
_STATUSES = "('active', 'finished', 'failed')"
_STATUSES_NOW = "('active', 'finished', 'failed', 'stopped')"


def upgrade() -> None:
    op.create_table(
        "deletions",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("study_id", sa.String(length=32), nullable=False),
        sa.Column("participant_id", sa.String(length=32), nullable=False),
        sa.Column("number", sa.Integer(), nullable=False),
        sa.Column("requested_by", sa.String(length=200), nullable=False),
        sa.Column("deleted_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(["study_id"], ["studies.id"],
                                name=op.f("fk_deletions_study_id_studies"), ondelete="CASCADE"),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_deletions")),
    )
    with op.batch_alter_table("deletions", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_deletions_study_id"), ["study_id"], unique=False)
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("completion_codes", sa.JSON(), nullable=False,
                                      server_default="{}"))
        batch_op.add_column(sa.Column("frame_origins", sa.JSON(), nullable=False,
                                      server_default="[]"))
        batch_op.add_column(sa.Column("time_limit_s", sa.Integer(), nullable=True))
        batch_op.add_column(sa.Column("inactivity_limit_s", sa.Integer(), nullable=True))
        batch_op.create_check_constraint("time_limit_s", "time_limit_s >= 1")
        batch_op.create_check_constraint("inactivity_limit_s", "inactivity_limit_s >= 1")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("last_active_at", sa.DateTime(timezone=True),
                                      nullable=True))
        batch_op.add_column(sa.Column("ended_at", sa.DateTime(timezone=True), nullable=True))
        batch_op.drop_constraint(op.f("ck_participants_stage"), type_="check")
        batch_op.create_check_constraint("stage", f"stage IN {_STAGES_NOW}")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_sessions_status"), type_="check")
        batch_op.create_check_constraint("status", f"status IN {_STATUSES_NOW}")


def downgrade() -> None:
    # the new stages had no place in a condition; "expired" is the nearest older one
    op.execute("UPDATE participants SET stage = 'expired' "
               "WHERE stage IN ('timed_out', 'returned', 'screened_out')")
    op.execute("UPDATE sessions SET status = 'finished' WHERE status = 'stopped'")
    with op.batch_alter_table("sessions", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_sessions_status"), type_="check")
        batch_op.create_check_constraint("status", f"status IN {_STATUSES}")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_participants_stage"), type_="check")
        batch_op.create_check_constraint("stage", f"stage IN {_STAGES}")
        batch_op.drop_column("ended_at")
        batch_op.drop_column("last_active_at")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_studies_inactivity_limit_s"), type_="check")
        batch_op.drop_constraint(op.f("ck_studies_time_limit_s"), type_="check")
        batch_op.drop_column("inactivity_limit_s")
        batch_op.drop_column("time_limit_s")
        batch_op.drop_column("frame_origins")
        batch_op.drop_column("completion_codes")
    with op.batch_alter_table("deletions", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_deletions_study_id"))
    op.drop_table("deletions")

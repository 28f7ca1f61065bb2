"""participants: a session only once the tasks begin, trials as they are reached, a resume
secret, the stage "expired"; studies: a cap of participants active at once.

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-18 17:40:00.000000

A participant's learning session is made when they begin the tasks, so
``participants.session_id`` may be ``NULL`` (until then), and their practice pairs and checks
are made one by one as they reach them: ``trials_ready`` (all of them made at the join) goes.
``resume_hash``: the sha256 of the secret kept by the joining browser's cookie; participants
enrolled before have none (they resume by their panel's session id only). ``expired``: a
participant who did not begin in time. Existing studies get the default cap of 200 active
participants.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

_STAGES = "('consent', 'instructions', 'tasks', 'complete', 'declined')"
_STAGES_NOW = "('consent', 'instructions', 'tasks', 'complete', 'declined', 'expired')"


def upgrade() -> None:
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.add_column(sa.Column("resume_hash", sa.String(length=64), nullable=True))
        batch_op.drop_column("trials_ready")
        batch_op.alter_column("session_id", existing_type=sa.String(length=32), nullable=True)
        batch_op.drop_constraint(op.f("ck_participants_stage"), type_="check")
        batch_op.create_check_constraint("stage", f"stage IN {_STAGES_NOW}")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.add_column(sa.Column("max_active_participants", sa.Integer(), nullable=False,
                                      server_default="200"))
        batch_op.create_check_constraint("max_active_participants",
                                         "max_active_participants >= 1")


def downgrade() -> None:
    # participants who never began have no session and nothing learned: they go
    op.execute("DELETE FROM participants WHERE session_id IS NULL")
    op.execute("UPDATE participants SET stage = 'declined' WHERE stage = 'expired'")
    with op.batch_alter_table("studies", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_studies_max_active_participants"), type_="check")
        batch_op.drop_column("max_active_participants")
    with op.batch_alter_table("participants", schema=None) as batch_op:
        batch_op.drop_constraint(op.f("ck_participants_stage"), type_="check")
        batch_op.create_check_constraint("stage", f"stage IN {_STAGES}")
        batch_op.alter_column("session_id", existing_type=sa.String(length=32), nullable=False)
        batch_op.drop_column("resume_hash")
        # a participant's missing trials are not made again by the older code: say they are
        batch_op.add_column(sa.Column("trials_ready", sa.Boolean(), nullable=False,
                                      server_default=sa.true()))

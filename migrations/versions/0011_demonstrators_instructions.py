"""Named demonstrator tokens per job (digests only), a job's instructions, and who handed a
query back as "not sure" (and until when it isn't theirs)

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-21 19:30:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.add_column(sa.Column("instructions", sa.Text(), nullable=True))
    op.create_table(
        "demonstrator_tokens",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("job_id", sa.String(length=32), nullable=False),
        sa.Column("name", sa.String(length=100), nullable=False),
        sa.Column("token_hash", sa.String(length=128), nullable=False),
        sa.Column("issued_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"]),
        sa.PrimaryKeyConstraint("id"),
        sa.UniqueConstraint("job_id", "name", name="uq_demonstrator_tokens_job_name"),
        sa.UniqueConstraint("token_hash"),
    )
    op.create_index("ix_demonstrator_tokens_job_id", "demonstrator_tokens", ["job_id"])
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.add_column(sa.Column("unsure_holder", sa.String(length=128), nullable=True))
        batch_op.add_column(sa.Column("unsure_until", sa.DateTime(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.drop_column("unsure_until")
        batch_op.drop_column("unsure_holder")
    op.drop_index("ix_demonstrator_tokens_job_id", table_name="demonstrator_tokens")
    op.drop_table("demonstrator_tokens")
    with op.batch_alter_table("jobs", schema=None) as batch_op:
        batch_op.drop_column("instructions")

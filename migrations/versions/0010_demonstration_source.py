"""demonstrations.upload_id: every demonstration has one source, an answer or an upload
(recorded elsewhere, handed in without a query); jobs.task: the task an "irl" job is given

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-21 19:10:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("jobs") as batch:
        batch.add_column(sa.Column("task", sa.JSON(), nullable=True))
    op.create_table(
        "uploads",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("job_id", sa.String(length=32), nullable=False),
        sa.Column("uploaded_by", sa.String(length=128), nullable=False),
        sa.Column("after_answer", sa.Integer(), nullable=False),
        sa.Column("created_at", sa.DateTime(), nullable=False),
        sa.ForeignKeyConstraint(["job_id"], ["jobs.id"], name=op.f("fk_uploads_job_id_jobs")),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_uploads")),
    )
    op.create_index(op.f("ix_uploads_job_id"), "uploads", ["job_id"], unique=False)
    # every stored demonstration so far came with an answer: each keeps it as its source
    with op.batch_alter_table("demonstrations") as batch:
        batch.add_column(sa.Column("upload_id", sa.Integer(), nullable=True))
        batch.alter_column("answer_id", existing_type=sa.Integer(), nullable=True)
        batch.create_foreign_key(op.f("fk_demonstrations_upload_id_uploads"), "uploads",
                                 ["upload_id"], ["id"])
        batch.create_index(op.f("ix_demonstrations_upload_id"), ["upload_id"], unique=False)
        batch.create_check_constraint(op.f("ck_demonstrations_one_source"),
                                      "(answer_id IS NULL) <> (upload_id IS NULL)")


def downgrade() -> None:
    # before this revision a demonstration came only with an answer: uploaded ones go
    op.execute("DELETE FROM demonstrations WHERE answer_id IS NULL")
    with op.batch_alter_table("demonstrations") as batch:
        batch.drop_constraint(op.f("ck_demonstrations_one_source"), type_="check")
        batch.drop_index(op.f("ix_demonstrations_upload_id"))
        batch.drop_constraint(op.f("fk_demonstrations_upload_id_uploads"), type_="foreignkey")
        batch.drop_column("upload_id")
        batch.alter_column("answer_id", existing_type=sa.Integer(), nullable=False)
    op.drop_index(op.f("ix_uploads_job_id"), table_name="uploads")
    op.drop_table("uploads")
    with op.batch_alter_table("jobs") as batch:
        batch.drop_column("task")

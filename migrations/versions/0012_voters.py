"""Who answered, as a voter (the token, never a self-declared name), and the voters a query
asked again can't be answered by (it needs another person's vote)

Revision ID: 0012
Revises: 0011
Create Date: 2026-12-21 23:40:00
"""

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0012"
down_revision: str | None = "0011"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("answers", schema=None) as batch_op:
        batch_op.add_column(sa.Column("voter", sa.String(length=160), nullable=True))
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.add_column(sa.Column("not_for", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("queries", schema=None) as batch_op:
        batch_op.drop_column("not_for")
    with op.batch_alter_table("answers", schema=None) as batch_op:
        batch_op.drop_column("voter")

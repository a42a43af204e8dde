"""maps.world and maps.labels: the map's world (null: the paper's) and labels given outright
(null: the world's labelling rule)

Revision ID: 0007
Revises: 0006
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("maps") as batch_op:
        batch_op.add_column(sa.Column("world", sa.JSON(), nullable=True))
        batch_op.add_column(sa.Column("labels", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("maps") as batch_op:
        batch_op.drop_column("labels")
        batch_op.drop_column("world")

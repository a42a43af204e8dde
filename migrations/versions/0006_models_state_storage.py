"""models.state stored uncompressed on PostgreSQL

A checkpoint is float tensors that pglz can't shrink: PostgreSQL tried on every write (about
8 ms of CPU for a 0.5 MB checkpoint) and kept it uncompressed anyway. EXTERNAL stores it out
of line without trying (2 ms). SQLite has no such setting.

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-15 12:30:00
"""

from collections.abc import Sequence

from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def _storage(kind: str) -> None:
    if op.get_bind().dialect.name == "postgresql":
        op.execute(f"ALTER TABLE models ALTER COLUMN state SET STORAGE {kind}")


def upgrade() -> None:
    _storage("EXTERNAL")


def downgrade() -> None:
    _storage("EXTENDED")  # bytea's own

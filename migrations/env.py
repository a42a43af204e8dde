"""Alembic environment: the models' metadata, batch mode for SQLite (ALTER support), and on
PostgreSQL one upgrade at a time: web processes and workers all upgrade the schema as they
start, and two that start together on a fresh database would both create its tables."""

from __future__ import annotations

from alembic import context
from sqlalchemy import engine_from_config, pool, text

from server.db.models import Base

config = context.config
target_metadata = Base.metadata
#: the transaction-scoped advisory lock an upgrade holds on PostgreSQL ("atig" + 1)
MIGRATION_LOCK = 0x61746968


def run_migrations_offline() -> None:
    context.configure(
        url=config.get_main_option("sqlalchemy.url"),
        target_metadata=target_metadata,
        literal_binds=True,
        render_as_batch=True,
        dialect_opts={"paramstyle": "named"},
    )
    with context.begin_transaction():
        context.run_migrations()


def run_migrations_online() -> None:
    connectable = config.attributes.get("connection")
    if connectable is None:
        connectable = engine_from_config(
            config.get_section(config.config_ini_section, {}), prefix="sqlalchemy.",
            poolclass=pool.NullPool)
        with connectable.connect() as connection:
            _run(connection)
    else:
        _run(connectable)


def _run(connection) -> None:
    context.configure(connection=connection, target_metadata=target_metadata,
                      render_as_batch=True, compare_type=True)
    with context.begin_transaction():
        if connection.dialect.name == "postgresql":
            # held to the commit (DDL is transactional here): whoever waited finds the schema
            # at head and has nothing to do
            connection.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK})
        context.run_migrations()


if context.is_offline_mode():
    run_migrations_offline()
else:
    run_migrations_online()

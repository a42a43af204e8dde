"""Alembic: upgrade -> downgrade -> upgrade on an empty database (SQLite and PostgreSQL);
models match migrations."""

import pytest
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext
from service_helpers import BOTH_BACKENDS
from sqlalchemy import create_engine, inspect, text

from server.db.models import Base
from server.db.session import downgrade, upgrade


@BOTH_BACKENDS
def test_upgrade_downgrade_upgrade_and_models_match(database_url):
    url = database_url
    upgrade(url)
    engine = create_engine(url)
    tables = set(inspect(engine).get_table_names())
    assert {"maps", "jobs", "queries", "answers", "demonstrations", "hypotheses", "models",
            "job_events", "secrets"} <= tables
    downgrade(url)
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    upgrade(url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn, opts={"compare_type": True}),
                                Base.metadata)
    engine.dispose()
    assert diff == []


@pytest.mark.postgres
def test_checkpoints_are_stored_without_a_compression_attempt_on_postgresql(postgres_url):
    # pglz can't shrink float tensors, and trying cost four times the write itself
    upgrade(postgres_url)
    engine = create_engine(postgres_url)
    storage = ("SELECT attstorage FROM pg_attribute "
               "WHERE attrelid = 'models'::regclass AND attname = 'state'")
    try:
        with engine.connect() as c:
            assert c.scalar(text(storage)) == "e"  # EXTERNAL
        downgrade(postgres_url, "0005")
        with engine.connect() as c:
            assert c.scalar(text(storage)) == "x"  # EXTENDED, bytea's own
    finally:
        engine.dispose()


def test_the_migrations_have_one_head_and_one_base():
    # several branches add migrations at once; merged, they must still form one chain
    from alembic.script import ScriptDirectory

    from server.db.session import MIGRATIONS, alembic_config

    script = ScriptDirectory.from_config(alembic_config("sqlite://"))
    assert len(script.get_heads()) == 1, script.get_heads()
    assert len(script.get_bases()) == 1, script.get_bases()
    # every file is on the chain (none left dangling beside it)
    assert len(list(script.walk_revisions())) == len(list((MIGRATIONS / "versions").glob("*.py")))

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


@BOTH_BACKENDS
def test_every_demonstration_keeps_one_source_across_0010(database_url):
    # before 0010 a demonstration came only with an answer; after it, from an answer or an
    # upload, never both, never neither; going back drops the uploaded ones
    from sqlalchemy.exc import IntegrityError

    url = database_url
    upgrade(url, "0009")
    engine = create_engine(url)
    rows = [
        "INSERT INTO maps (id, height, width, grid, slip, created_at) "
        "VALUES ('m', 1, 1, '[[0]]', 0, '2027-01-01')",
        "INSERT INTO jobs (id, map_id, method, params, status, phase, iteration, history, "
        "questions_asked, questions_answered, answers_seen, revision, claim, token_hash, "
        "cancel_requested, created_at, updated_at) VALUES ('j', 'm', 'atig-dirl', '{}', "
        "'waiting', 'w', 0, '[]', 0, 0, 0, 0, 0, 'h', false, '2027-01-01', '2027-01-01')",
        "INSERT INTO queries (id, job_id, seq, kind, key, purpose, demonstrations_wanted, "
        "status, created_at) VALUES ('q', 'j', 1, 'demonstrate', 'd:0', '', 1, 'answered', "
        "'2027-01-01')",
        "INSERT INTO answers (id, query_id, job_id, accepted, digest, created_at) "
        "VALUES (1, 'q', 'j', true, 'x', '2027-01-01')",
        "INSERT INTO demonstrations (job_id, answer_id, start_row, start_col, actions, word) "
        "VALUES ('j', 1, 0, 0, '[]', '[0]')",
    ]
    try:
        with engine.begin() as c:
            for r in rows:
                c.execute(text(r))
        upgrade(url)
        with engine.begin() as c:
            assert c.execute(text("SELECT answer_id, upload_id FROM demonstrations")).all() \
                == [(1, None)]
            assert c.scalar(text("SELECT task FROM jobs")) is None
            c.execute(text("INSERT INTO uploads (id, job_id, uploaded_by, after_answer, "
                           "created_at) VALUES (1, 'j', 'admin', 1, '2027-01-01')"))
            c.execute(text("INSERT INTO demonstrations (job_id, upload_id, start_row, "
                           "start_col, actions, word) VALUES ('j', 1, 0, 0, '[]', '[0]')"))
        for answer_id, upload_id in (("NULL", "NULL"), ("1", "1")):
            with pytest.raises(IntegrityError), engine.begin() as c:
                c.execute(text(f"INSERT INTO demonstrations (job_id, answer_id, upload_id, "
                               f"start_row, start_col, actions, word) VALUES ('j', "
                               f"{answer_id}, {upload_id}, 0, 0, '[]', '[0]')"))
        downgrade(url, "0009")
        with engine.begin() as c:
            assert c.execute(text("SELECT answer_id FROM demonstrations")).all() == [(1,)]
            assert "uploads" not in inspect(c).get_table_names()
    finally:
        engine.dispose()

"""The alembic migrations on SQLite and PostgreSQL: they build exactly the models' schema,
adopt a database made before migrations existed, and go down and up again."""

from datetime import UTC, datetime

import pytest
from alembic import command
from alembic.autogenerate import compare_metadata
from alembic.config import Config
from alembic.migration import MigrationContext
from sqlalchemy import insert, inspect, text

from services.job_database import MIGRATIONS, JobRepository, create_schema, make_engine
from services.job_models import ApiKey, Base, Job
from tests.services.test_job_database import postgres_url  # noqa: F401  (a fixture)

HEAD = "0003"


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'jobs.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    engine = make_engine(url)
    yield engine
    with engine.begin() as connection:
        connection.execute(text("DROP TABLE IF EXISTS alembic_version"))
    Base.metadata.drop_all(engine)
    engine.dispose()


def drift(engine) -> list:
    with engine.connect() as connection:
        context = MigrationContext.configure(connection, opts={"compare_type": True})
        return compare_metadata(context, Base.metadata)


def revision(engine) -> str:
    with engine.connect() as connection:
        return connection.execute(text("SELECT version_num FROM alembic_version")).scalar()


def test_the_migrations_build_the_models_schema(engine):
    create_schema(engine)
    assert revision(engine) == HEAD
    assert drift(engine) == []
    create_schema(engine)  # again: nothing to do
    repository = JobRepository(engine)
    key, _ = repository.create_key("k")
    job = repository.create_job(key.id, "bakedsdf", "tiny")
    upload, _ = repository.open_upload(job.id, "a.jpg", 10, "a" * 64, 16384)
    assert repository.add_chunk(upload.id, 0, 10, "b" * 64).received == (0,)


def test_a_database_from_before_migrations_is_adopted_and_upgraded(engine):
    # What create_all used to make: migration 0001's tables (its jobs table has no later
    # column), without alembic's record of them.
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.upgrade(config, "0001")
        connection.execute(text("DROP TABLE alembic_version"))
    assert "driver_id" not in {c["name"] for c in inspect(engine).get_columns("jobs")}
    # A key and a job in it, written as that schema's columns (today's model has more).
    now = datetime.now(UTC)
    with engine.begin() as connection:
        connection.execute(
            insert(ApiKey.__table__).values(
                id="k1", name="k", token_hash="0" * 64, prefix="kiln_abc", admin=False,
                created_at=now,
            )
        )  # fmt: skip
        connection.execute(
            insert(Job.__table__).values(
                id="j1", key_id="k1", method="bakedsdf", preset="tiny", overrides=[],
                state="uploading", created_at=now, updated_at=now,
            )
        )  # fmt: skip
    create_schema(engine)
    assert revision(engine) == HEAD and drift(engine) == []
    job = JobRepository(engine).job("j1")
    assert (job.state, job.driver_id) == ("uploading", None)
    assert "upload_sessions" in inspect(engine).get_table_names()


def test_the_migrations_go_down_and_up_again(engine):
    create_schema(engine)
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "0001")
    assert "upload_chunks" not in inspect(engine).get_table_names()
    with engine.begin() as connection:
        config.attributes["connection"] = connection
        command.downgrade(config, "base")
    assert set(inspect(engine).get_table_names()) <= {"alembic_version"}
    create_schema(engine)
    assert revision(engine) == HEAD and drift(engine) == []

"""Alembic's environment: migrations run on the connection `services.job_database.migrate`
hands over (`config.attributes["connection"]`); there is no alembic.ini and no URL here."""

from alembic import context

from services.job_models import Base

connection = context.config.attributes["connection"]
context.configure(
    connection=connection,
    target_metadata=Base.metadata,
    render_as_batch=connection.dialect.name == "sqlite",  # SQLite alters tables by copying
)
with context.begin_transaction():
    context.run_migrations()

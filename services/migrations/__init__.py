"""The job database's alembic migrations (`services.job_database.migrate` applies them)."""

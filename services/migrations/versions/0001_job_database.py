"""The job database: API keys, jobs and their uploaded files.

Revision ID: 0001
Revises:
"""

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

UTC_TIME = sa.DateTime(timezone=True)  # services.job_models.UtcDateTime's column type


def upgrade() -> None:
    op.create_table(
        "api_keys",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("name", sa.String(200), nullable=False),
        sa.Column("token_hash", sa.String(64), nullable=False, unique=True),
        sa.Column("prefix", sa.String(8), nullable=False),
        sa.Column("admin", sa.Boolean, nullable=False),
        sa.Column("created_at", UTC_TIME, nullable=False),
    )
    op.create_table(
        "jobs",
        sa.Column("id", sa.String(32), primary_key=True),
        sa.Column("key_id", sa.String(32), sa.ForeignKey("api_keys.id"), nullable=False),
        sa.Column("method", sa.String(16), nullable=False),
        sa.Column("preset", sa.String(64), nullable=False),
        sa.Column("overrides", sa.JSON, nullable=False),
        sa.Column("idempotency_key", sa.String(200)),
        sa.Column("state", sa.String(16), nullable=False),
        sa.Column("stage", sa.String(64)),
        sa.Column("percent", sa.Float, nullable=False),
        sa.Column("error", sa.Text),
        sa.Column("error_stage", sa.String(64)),
        sa.Column("created_at", UTC_TIME, nullable=False),
        sa.Column("updated_at", UTC_TIME, nullable=False),
        sa.Column("queued_at", UTC_TIME),
        sa.Column("started_at", UTC_TIME),
        sa.Column("finished_at", UTC_TIME),
        sa.Column("heartbeat_at", UTC_TIME),
        sa.Column("worker_id", sa.String(200)),
        sa.Column("attempts", sa.Integer, nullable=False),
        sa.Column("cancel_requested", sa.Boolean, nullable=False),
        sa.Column("restart_from", sa.String(64)),
        sa.Column("upload_bytes", sa.BigInteger, nullable=False),
        sa.Column("upload_files", sa.Integer, nullable=False),
        sa.UniqueConstraint("key_id", "idempotency_key", name="uq_jobs_key_idempotency"),
        sa.CheckConstraint("method IN ('bakedsdf', 'bog')", name="ck_jobs_method"),
        sa.CheckConstraint(
            "state IN ('uploading', 'queued', 'running', 'succeeded', 'failed', 'cancelled')",
            name="ck_jobs_state",
        ),
    )
    op.create_index("ix_jobs_state_queued_at", "jobs", ["state", "queued_at"])
    op.create_index("ix_jobs_key_created_at", "jobs", ["key_id", "created_at"])
    op.create_table(
        "job_files",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column(
            "job_id",
            sa.String(32),
            sa.ForeignKey("jobs.id", ondelete="CASCADE"),
            nullable=False,
        ),
        sa.Column("name", sa.String(255), nullable=False),
        sa.Column("size", sa.BigInteger, nullable=False),
        sa.Column("sha256", sa.String(64), nullable=False),
        sa.Column("uploaded_at", UTC_TIME, nullable=False),
        sa.UniqueConstraint("job_id", "name", name="uq_job_files_job_name"),
    )


def downgrade() -> None:
    op.drop_table("job_files")
    op.drop_index("ix_jobs_key_created_at", table_name="jobs")
    op.drop_index("ix_jobs_state_queued_at", table_name="jobs")
    op.drop_table("jobs")
    op.drop_table("api_keys")

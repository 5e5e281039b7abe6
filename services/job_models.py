"""The job database's tables (API keys, jobs, the files uploaded to each job) and the frozen
records `services.job_database` returns for their rows.

Terms: a *key* is an API key (only the sha256 hex of its token is stored, with the token's first
8 characters for display); a *job* is one reconstruction, owned by one key; its *state* is one
of `STATES` and its *stage* the pipeline stage it is in (a free string here: stage names belong
to `pipeline/`); a *file* is one uploaded photo (or `transforms.json`), unique by name within its
job; an *upload* is a chunked upload of one file still in progress, and its *chunks* the pieces
received so far. Times are UTC and timezone-aware on both backends (`UtcDateTime`). Only
`services.job_database` touches the tables; callers get the records (`KeyRecord`, `JobRecord`,
`FileRecord`, importable from either module), never rows.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Dialect,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    TypeDecorator,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

METHODS = ("bakedsdf", "bog")
STATES = ("uploading", "queued", "running", "succeeded", "failed", "cancelled")
TERMINAL_STATES = ("succeeded", "failed", "cancelled")


def _sql_list(values: tuple[str, ...]) -> str:
    return ", ".join(f"'{value}'" for value in values)


class UtcDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC datetime: `timestamptz` on PostgreSQL, naive UTC text on SQLite.

    Naive datetimes are refused on the way in, so no local time is ever stored by mistake.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError(f"naive datetime {value!r}: pass a timezone-aware one")
        value = value.astimezone(UTC)
        # SQLite keeps text: naive UTC sorts and compares correctly as text.
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


class Base(DeclarativeBase):
    """Declarative base of the job database; `Base.metadata` holds all its tables."""


class ApiKey(Base):
    """An API key. `token_hash` is the sha256 hex of the token; the token is never stored."""

    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    name: Mapped[str] = mapped_column(String(200))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    prefix: Mapped[str] = mapped_column(String(8))
    admin: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class Job(Base):
    """One reconstruction job; `percent` is 0-100 within the current `stage`."""

    __tablename__ = "jobs"
    __table_args__ = (
        UniqueConstraint("key_id", "idempotency_key", name="uq_jobs_key_idempotency"),
        CheckConstraint(f"method IN ({_sql_list(METHODS)})", name="ck_jobs_method"),
        CheckConstraint(f"state IN ({_sql_list(STATES)})", name="ck_jobs_state"),
        Index("ix_jobs_state_queued_at", "state", "queued_at"),
        Index("ix_jobs_key_created_at", "key_id", "created_at"),
    )

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    key_id: Mapped[str] = mapped_column(ForeignKey("api_keys.id"))
    method: Mapped[str] = mapped_column(String(16))
    preset: Mapped[str] = mapped_column(String(64))
    overrides: Mapped[list[str]] = mapped_column(JSON)
    idempotency_key: Mapped[str | None] = mapped_column(String(200))
    state: Mapped[str] = mapped_column(String(16))
    stage: Mapped[str | None] = mapped_column(String(64))
    percent: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text)
    error_stage: Mapped[str | None] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)
    updated_at: Mapped[datetime] = mapped_column(UtcDateTime)
    queued_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    started_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    heartbeat_at: Mapped[datetime | None] = mapped_column(UtcDateTime)
    worker_id: Mapped[str | None] = mapped_column(String(200))
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    restart_from: Mapped[str | None] = mapped_column(String(64))
    # Cluster mode: the Ray job (its submission id) running this job's driver.
    driver_id: Mapped[str | None] = mapped_column(String(200))
    upload_bytes: Mapped[int] = mapped_column(BigInteger, default=0)
    upload_files: Mapped[int] = mapped_column(Integer, default=0)


class JobFile(Base):
    """One uploaded file of a job: `size` in bytes, `sha256` hex of its content."""

    __tablename__ = "job_files"
    __table_args__ = (UniqueConstraint("job_id", "name", name="uq_job_files_job_name"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(255))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    uploaded_at: Mapped[datetime] = mapped_column(UtcDateTime)


class UploadSession(Base):
    """A chunked upload of one file into a job (`services.chunked_uploads`): the file's name,
    `size` in bytes and `sha256` as the client declared them, cut into `chunks` pieces of
    `chunk_size` bytes (the last one shorter)."""

    __tablename__ = "upload_sessions"
    __table_args__ = (UniqueConstraint("job_id", "name", name="uq_upload_sessions_job_name"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    job_id: Mapped[str] = mapped_column(ForeignKey("jobs.id", ondelete="CASCADE"))
    name: Mapped[str] = mapped_column(String(255))
    size: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    chunk_size: Mapped[int] = mapped_column(Integer)
    chunks: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[datetime] = mapped_column(UtcDateTime)


class UploadChunk(Base):
    """One received chunk of an upload session: its index (0-based), size and sha256 hex."""

    __tablename__ = "upload_chunks"

    upload_id: Mapped[str] = mapped_column(
        ForeignKey("upload_sessions.id", ondelete="CASCADE"), primary_key=True
    )
    index: Mapped[int] = mapped_column(Integer, primary_key=True)
    size: Mapped[int] = mapped_column(Integer)
    sha256: Mapped[str] = mapped_column(String(64))


# Records: what the repository returns, frozen and detached from any session.


@dataclass(frozen=True)
class KeyRecord:
    """An API key as callers see it: no token, no hash."""

    id: str
    name: str
    prefix: str
    admin: bool
    created_at: datetime


@dataclass(frozen=True)
class JobRecord:
    """A job as callers see it; `overrides` are "key=value" strings, `percent` 0-100."""

    id: str
    key_id: str
    method: str
    preset: str
    overrides: tuple[str, ...]
    idempotency_key: str | None
    state: str
    stage: str | None
    percent: float
    error: str | None
    error_stage: str | None
    created_at: datetime
    updated_at: datetime
    queued_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    heartbeat_at: datetime | None
    worker_id: str | None
    attempts: int
    cancel_requested: bool
    restart_from: str | None
    upload_bytes: int
    upload_files: int
    driver_id: str | None = None


@dataclass(frozen=True)
class FileRecord:
    """One uploaded file: `size` in bytes, `sha256` hex of its content."""

    job_id: str
    name: str
    size: int
    sha256: str
    uploaded_at: datetime


@dataclass(frozen=True)
class UploadRecord:
    """A chunked upload in progress; `received` are the indices of the chunks stored so far."""

    id: str
    job_id: str
    name: str
    size: int
    sha256: str
    chunk_size: int
    chunks: int
    created_at: datetime
    received: tuple[int, ...] = ()

    def chunk_length(self, index: int) -> int:
        """Bytes chunk `index` must hold: `chunk_size`, the last one the remainder."""
        return min(self.chunk_size, self.size - index * self.chunk_size)

    @property
    def missing(self) -> tuple[int, ...]:
        have = set(self.received)
        return tuple(i for i in range(self.chunks) if i not in have)

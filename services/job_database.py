"""The job database: an engine factory and `JobRepository`, the only code that touches its tables.

SQLite (WAL) is the embedded default; PostgreSQL (`postgresql+psycopg://...`) the deployment one.
`create_schema` applies the alembic migrations (`services/migrations/`) up to the newest.

Terms: a *key* is an API key, a *job* one reconstruction owned by a key, a *file* one upload of a
job (see `services.job_models`). Every repository method is its own transaction and returns
frozen records (`KeyRecord`, `JobRecord`, `FileRecord`), never ORM rows. Job states move

    uploading --commit--> queued --claim_next--> running --finish--> succeeded | failed | cancelled
    uploading | queued --request_cancel--> cancelled
    succeeded | failed | cancelled --restart--> queued
    running --requeue_stale (heartbeat too old) | requeue (driver stopped)--> queued

and each move is one conditional UPDATE (`WHERE state IN expected`) that reports whether it
happened, so two API replicas or drivers never both make the same move. Times are UTC,
timezone-aware, read from the repository's `clock`.
"""

from __future__ import annotations

import hashlib
import secrets
import uuid
from collections.abc import Callable, Iterable
from contextlib import AbstractContextManager
from dataclasses import fields, replace
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import (
    Engine,
    create_engine,
    delete,
    event,
    func,
    inspect,
    or_,
    select,
    text,
    update,
)
from sqlalchemy.engine import make_url
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, sessionmaker

from pipeline.errors import ConfigError, InputError, KilnError
from services.job_models import (
    METHODS,
    STATES,
    TERMINAL_STATES,
    ApiKey,
    FileRecord,
    Job,
    JobFile,
    JobRecord,
    KeyRecord,
    UploadChunk,
    UploadRecord,
    UploadSession,
)

SQLITE_BUSY_TIMEOUT_MS = 30_000
MIGRATIONS = Path(__file__).resolve().parent / "migrations"
MIGRATION_LOCK = 0x6B696C6E  # "kiln": the advisory lock id held while migrating
TOKEN_PREFIX = "kiln_"
DISPLAY_PREFIX_CHARS = 8


class JobNotFound(KilnError, LookupError):
    """No job has this id."""

    def __init__(self, job_id: str):
        super().__init__(f"no job {job_id!r}")
        self.job_id = job_id


class UploadNotFound(KilnError, LookupError):
    """No chunked upload in progress has this id (completed, abandoned or never opened)."""

    def __init__(self, upload_id: str):
        super().__init__(f"no upload {upload_id!r} in progress (completed or abandoned?)")
        self.upload_id = upload_id


class JobStateError(InputError):
    """The job is not in a state that allows this; the message says which state it needs."""


def make_engine(url: str) -> Engine:
    """An engine for `url`: SQLite gets WAL, foreign keys and a busy timeout (and its file's
    folder is made if missing, for a fresh data directory); other URLs are used as given."""
    parsed = make_url(url)
    if parsed.get_backend_name() != "sqlite":
        return create_engine(url, pool_pre_ping=True)
    if (
        parsed.database
        and parsed.database != ":memory:"
        and not parsed.database.startswith("file:")
    ):
        Path(parsed.database).parent.mkdir(parents=True, exist_ok=True)
    engine = create_engine(url, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000})
    event.listen(engine, "connect", _sqlite_pragmas)
    return engine


def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
    cursor = dbapi_connection.cursor()
    cursor.execute("PRAGMA journal_mode=WAL")
    cursor.execute("PRAGMA synchronous=NORMAL")  # durable enough under WAL, far fewer fsyncs
    cursor.execute("PRAGMA foreign_keys=ON")
    cursor.execute(f"PRAGMA busy_timeout={SQLITE_BUSY_TIMEOUT_MS}")
    cursor.close()


def create_schema(engine: Engine) -> None:
    """Bring the job database to the newest migration (`services/migrations/`, alembic).

    A database made before there were migrations (its tables, no `alembic_version`) is first
    marked as at migration 0001, which is what it holds. On PostgreSQL an advisory lock keeps
    two replicas starting at once from migrating together.
    """
    from alembic import command  # loaded only here: the repository itself does not need it
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    with engine.begin() as connection:
        if connection.dialect.name == "postgresql":
            connection.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK})
        config.attributes["connection"] = connection
        tables = inspect(connection).get_table_names()
        if "jobs" in tables and "alembic_version" not in tables:
            command.stamp(config, "0001")
        command.upgrade(config, "head")


def hash_token(token: str) -> str:
    """sha256 hex of an API token: what the database keeps instead of the token."""
    return hashlib.sha256(token.encode()).hexdigest()


def _utc_now() -> datetime:
    return datetime.now(UTC)


def _record(cls: type, row: Any) -> Any:
    return cls(**{field.name: getattr(row, field.name) for field in fields(cls)})


def _job_record(row: Job) -> JobRecord:
    return replace(_record(JobRecord, row), overrides=tuple(row.overrides))


class JobRepository:
    """Keys, jobs and their files in one database; each method is one transaction."""

    def __init__(self, engine: Engine, clock: Callable[[], datetime] = _utc_now):
        self._sessions = sessionmaker(engine, expire_on_commit=False)
        self._clock = clock

    def _begin(self) -> AbstractContextManager[Session]:
        return self._sessions.begin()

    # Keys

    def create_key(self, name: str, admin: bool = False) -> tuple[KeyRecord, str]:
        """A new key and its token; the token is shown this once and never stored."""
        token = TOKEN_PREFIX + secrets.token_urlsafe(32)
        row = ApiKey(
            id=uuid.uuid4().hex,
            name=name,
            token_hash=hash_token(token),
            prefix=token[:DISPLAY_PREFIX_CHARS],
            admin=admin,
            created_at=self._clock(),
        )
        with self._begin() as session:
            session.add(row)
            session.flush()
            return _record(KeyRecord, row), token

    def authenticate(self, token: str) -> KeyRecord | None:
        """The key whose token this is, or None.

        Found by the token's hash: the index compares sha256 digests, which an attacker cannot
        steer byte by byte, so its timing tells nothing about valid tokens.
        """
        query = select(ApiKey).where(ApiKey.token_hash == hash_token(token))
        with self._begin() as session:
            row = session.scalar(query)
            return None if row is None else _record(KeyRecord, row)

    # Jobs

    def create_job(
        self,
        key_id: str,
        method: str,
        preset: str,
        overrides: Iterable[str] = (),
        idempotency_key: str | None = None,
    ) -> JobRecord:
        """A new job in state 'uploading'; the same key and idempotency key give the same job."""
        overrides = list(overrides)
        _check_job_args(method, overrides)
        if idempotency_key is not None and (found := self._idempotent(key_id, idempotency_key)):
            return found
        now = self._clock()
        row = Job(
            id=uuid.uuid4().hex,
            key_id=key_id,
            method=method,
            preset=preset,
            overrides=overrides,
            idempotency_key=idempotency_key,
            state="uploading",
            percent=0.0,
            created_at=now,
            updated_at=now,
            attempts=0,
            cancel_requested=False,
            upload_bytes=0,
            upload_files=0,
        )
        try:
            with self._begin() as session:
                session.add(row)
                session.flush()
                return _job_record(row)
        except IntegrityError:
            # A concurrent request with the same idempotency key may have won the insert.
            if idempotency_key is None:
                raise
            found = self._idempotent(key_id, idempotency_key)
            if found is None:
                raise
            return found

    def _idempotent(self, key_id: str, idempotency_key: str) -> JobRecord | None:
        query = select(Job).where(Job.key_id == key_id, Job.idempotency_key == idempotency_key)
        with self._begin() as session:
            row = session.scalar(query)
            return None if row is None else _job_record(row)

    def job(self, job_id: str) -> JobRecord | None:
        """The job, whoever owns it: for trusted callers (driver, dispatcher), not for routes."""
        with self._begin() as session:
            row = session.get(Job, job_id)
            return None if row is None else _job_record(row)

    def get_job(self, job_id: str, key: KeyRecord) -> JobRecord | None:
        """The job if `key` owns it or is an admin key, else None (as if it did not exist)."""
        found = self.job(job_id)
        if found is None or not (key.admin or found.key_id == key.id):
            return None
        return found

    def list_jobs(
        self, key: KeyRecord, state: str | None = None, offset: int = 0, limit: int = 50
    ) -> tuple[list[JobRecord], int]:
        """One page of `key`'s jobs (every key's for an admin key), newest first, and the total."""
        if offset < 0 or limit < 1:
            raise ValueError(f"offset must be >= 0 and limit >= 1, got {offset} and {limit}")
        where = [] if key.admin else [Job.key_id == key.id]
        if state is not None:
            where.append(Job.state == _checked_state(state))
        page = select(Job).where(*where).order_by(Job.created_at.desc(), Job.id.desc())
        with self._begin() as session:
            total = session.scalar(select(func.count()).select_from(Job).where(*where))
            rows = session.scalars(page.offset(offset).limit(limit))
            return [_job_record(row) for row in rows], total or 0

    def delete_job(self, job_id: str) -> bool:
        """Delete the job and (by cascade) its file rows; False if there was no such job."""
        with self._begin() as session:
            result = session.execute(
                delete(Job).where(Job.id == job_id).execution_options(synchronize_session=False)
            )
            return result.rowcount == 1

    def counts_by_state(self) -> dict[str, int]:
        """How many jobs are in each state, every state listed (0 where none)."""
        query = select(Job.state, func.count()).group_by(Job.state)
        with self._begin() as session:
            counts = {state: count for state, count in session.execute(query)}
        return {state: counts.get(state, 0) for state in STATES}

    # Files

    def add_file(self, job_id: str, name: str, size: int, sha256: str) -> FileRecord:
        """Record an uploaded file, replacing one of the same name; keeps the job's totals.

        Raises `JobNotFound`, or `JobStateError` unless the job is 'uploading'.
        """
        with self._begin() as session:
            return self._add_file(session, job_id, name, size, sha256, self._clock())

    def _add_file(
        self, session: Session, job_id: str, name: str, size: int, sha256: str, now: datetime
    ) -> FileRecord:
        self._lock_uploading(session, job_id, now, "files can be added")
        row = session.scalar(select(JobFile).where(JobFile.job_id == job_id, JobFile.name == name))
        added_bytes, added_files = size - (row.size if row else 0), 0 if row else 1
        if row is None:
            row = JobFile(job_id=job_id, name=name)
            session.add(row)
        row.size, row.sha256, row.uploaded_at = size, sha256, now
        session.execute(
            update(Job)
            .where(Job.id == job_id)
            .values(
                upload_bytes=Job.upload_bytes + added_bytes,
                upload_files=Job.upload_files + added_files,
            )
        )
        session.flush()
        return _record(FileRecord, row)

    def _lock_uploading(self, session: Session, job_id: str, now: datetime, action: str) -> None:
        # Touching the job row first takes its lock (the write lock on SQLite), which orders
        # concurrent uploads to one job and refuses jobs no longer uploading.
        if not self._move(session, job_id, ("uploading",), updated_at=now):
            self._raise_not_uploading(session, job_id, action)

    def files(self, job_id: str) -> list[FileRecord]:
        """The job's files, by name."""
        query = select(JobFile).where(JobFile.job_id == job_id).order_by(JobFile.name)
        with self._begin() as session:
            return [_record(FileRecord, row) for row in session.scalars(query)]

    # Chunked uploads

    def open_upload(
        self, job_id: str, name: str, size: int, sha256: str, chunk_size: int
    ) -> tuple[UploadRecord, str | None]:
        """The job's upload of `name` with this size and sha256: the one in progress (resumed,
        its own chunk size kept) or a new one. Returns it and the id of an upload of the same
        name with other content that it replaced (its chunks are the caller's to delete).

        Raises `JobNotFound`, or `JobStateError` unless the job is 'uploading'.
        """
        now = self._clock()
        with self._begin() as session:
            self._lock_uploading(session, job_id, now, "uploads can start")
            row = session.scalar(
                select(UploadSession).where(
                    UploadSession.job_id == job_id, UploadSession.name == name
                )
            )
            replaced = None
            if row is not None and (row.size, row.sha256) == (size, sha256):
                return self._upload_record(session, row), None
            if row is not None:
                replaced = row.id
                session.delete(row)
                session.flush()
            row = UploadSession(
                id=uuid.uuid4().hex,
                job_id=job_id,
                name=name,
                size=size,
                sha256=sha256,
                chunk_size=chunk_size,
                chunks=-(-size // chunk_size),
                created_at=now,
            )
            session.add(row)
            session.flush()
            return self._upload_record(session, row), replaced

    def upload(self, job_id: str, upload_id: str) -> UploadRecord | None:
        """The job's upload in progress with this id, with its received chunks, or None."""
        with self._begin() as session:
            row = session.get(UploadSession, upload_id)
            if row is None or row.job_id != job_id:
                return None
            return self._upload_record(session, row)

    def uploads(self, job_id: str) -> list[UploadRecord]:
        """The job's uploads in progress, by name."""
        query = select(UploadSession).where(UploadSession.job_id == job_id)
        with self._begin() as session:
            rows = session.scalars(query.order_by(UploadSession.name)).all()
            return [self._upload_record(session, row) for row in rows]

    def add_chunk(self, upload_id: str, index: int, size: int, sha256: str) -> UploadRecord:
        """Record chunk `index` as received (again: the newer replaces it).

        Raises `UploadNotFound` when the upload is gone, `JobStateError` unless its job is
        'uploading'.
        """
        now = self._clock()
        with self._begin() as session:
            upload = session.get(UploadSession, upload_id)
            if upload is None:
                raise UploadNotFound(upload_id)
            self._lock_uploading(session, upload.job_id, now, "chunks can be added")
            row = session.get(UploadChunk, (upload_id, index))
            if row is None:
                row = UploadChunk(upload_id=upload_id, index=index)
                session.add(row)
            row.size, row.sha256 = size, sha256
            session.flush()
            return self._upload_record(session, upload)

    def complete_upload(self, upload_id: str) -> FileRecord:
        """The upload's file, recorded as the job's (`add_file`); the upload is closed in the
        same transaction. Raises `UploadNotFound` or `JobStateError`."""
        now = self._clock()
        with self._begin() as session:
            upload = session.get(UploadSession, upload_id)
            if upload is None:
                raise UploadNotFound(upload_id)
            job_id, name, size, sha256 = upload.job_id, upload.name, upload.size, upload.sha256
            session.delete(upload)
            return self._add_file(session, job_id, name, size, sha256, now)

    def close_upload(self, upload_id: str) -> bool:
        """Forget the upload and its chunks' records; False if there was none."""
        with self._begin() as session:
            result = session.execute(
                delete(UploadSession)
                .where(UploadSession.id == upload_id)
                .execution_options(synchronize_session=False)
            )
            return result.rowcount == 1

    @staticmethod
    def _upload_record(session: Session, row: UploadSession) -> UploadRecord:
        query = select(UploadChunk.index).where(UploadChunk.upload_id == row.id)
        received = tuple(sorted(session.scalars(query)))
        names = [field.name for field in fields(UploadRecord) if field.name != "received"]
        return UploadRecord(**{name: getattr(row, name) for name in names}, received=received)

    def _raise_not_uploading(self, session: Session, job_id: str, action: str) -> None:
        state = session.scalar(select(Job.state).where(Job.id == job_id))
        if state is None:
            raise JobNotFound(job_id)
        raise JobStateError(f"job {job_id} is {state}: {action} only while it is uploading")

    # State changes

    def _move(self, session: Session, job_id: str, expected: Iterable[str], **values: Any) -> bool:
        """One conditional UPDATE of a job in one of `expected` states; whether it matched."""
        result = session.execute(
            update(Job)
            .where(Job.id == job_id, Job.state.in_(tuple(expected)))
            .values(**values)
            .execution_options(synchronize_session=False)
        )
        return result.rowcount == 1

    def _transition(
        self, job_id: str, expected: Iterable[str], now: datetime, **values: Any
    ) -> bool:
        with self._begin() as session:
            return self._move(session, job_id, expected, updated_at=now, **values)

    def commit(self, job_id: str) -> bool:
        """uploading -> queued: the upload is complete and the job waits for a worker."""
        now = self._clock()
        return self._transition(job_id, ("uploading",), now, state="queued", queued_at=now)

    def claim_next(self, worker_id: str) -> JobRecord | None:
        """The oldest queued job, now running for `worker_id`; None if none is queued.

        PostgreSQL locks the candidate with `FOR UPDATE SKIP LOCKED`, so concurrent claimers
        take different jobs; SQLite ignores the lock clause and a claimer that loses the
        conditional UPDATE picks again. Each lost race means another claimer won, so it ends.
        """
        oldest = (
            select(Job.id)
            .where(Job.state == "queued")
            .order_by(Job.queued_at, Job.id)
            .limit(1)
            .with_for_update(skip_locked=True)
        )
        while True:
            now = self._clock()
            with self._begin() as session:
                job_id = session.scalar(oldest)
                if job_id is None:
                    return None
                claimed = self._move(
                    session,
                    job_id,
                    ("queued",),
                    state="running",
                    attempts=Job.attempts + 1,
                    worker_id=worker_id,
                    driver_id=None,
                    started_at=now,
                    heartbeat_at=now,
                    updated_at=now,
                )
                if claimed:
                    return _job_record(session.get(Job, job_id, populate_existing=True))

    def set_driver(self, job_id: str, driver_id: str) -> bool:
        """Record the Ray job that runs the running job's driver on the cluster."""
        now = self._clock()
        return self._transition(job_id, ("running",), now, driver_id=driver_id, heartbeat_at=now)

    def release(self, job_id: str) -> bool:
        """The running job's dispatcher stops following its cluster driver, which runs on: the
        next dispatcher to look (`adopt`) follows it without waiting for its heartbeat to age.
        False if the job is not running on a cluster driver."""
        query = (
            update(Job)
            .where(Job.id == job_id, Job.state == "running", Job.driver_id.is_not(None))
            .values(worker_id=None, updated_at=self._clock())
            .execution_options(synchronize_session=False)
        )
        with self._begin() as session:
            return session.execute(query).rowcount == 1

    def adopt(self, worker_id: str, older_than_s: float) -> list[JobRecord]:
        """Running jobs whose driver runs on the cluster (a `driver_id`) and that no dispatcher
        follows (released, or silent for `older_than_s`), now followed by `worker_id`."""
        now = self._clock()
        orphaned = (
            Job.state == "running",
            Job.driver_id.is_not(None),
            or_(Job.worker_id.is_(None), Job.heartbeat_at < now - timedelta(seconds=older_than_s)),
        )
        adopted = []
        with self._begin() as session:
            for job_id in session.scalars(select(Job.id).where(*orphaned).order_by(Job.id)):
                taken = session.execute(
                    update(Job)
                    .where(Job.id == job_id, *orphaned)
                    .values(worker_id=worker_id, heartbeat_at=now, updated_at=now)
                    .execution_options(synchronize_session=False)
                )
                if taken.rowcount == 1:
                    adopted.append(_job_record(session.get(Job, job_id, populate_existing=True)))
        return adopted

    def heartbeat(self, job_id: str) -> bool:
        """Record that the running job's worker is alive; False if it is not running."""
        now = self._clock()
        return self._transition(job_id, ("running",), now, heartbeat_at=now)

    def set_progress(self, job_id: str, stage: str, percent: float) -> bool:
        """Set the running job's stage and percent (0-100); also a heartbeat."""
        if not 0.0 <= percent <= 100.0:
            raise ValueError(f"percent must be within 0-100, got {percent}")
        now = self._clock()
        return self._transition(
            job_id, ("running",), now, stage=stage, percent=percent, heartbeat_at=now
        )

    def finish(
        self, job_id: str, state: str, error: str | None = None, error_stage: str | None = None
    ) -> bool:
        """running -> succeeded | failed | cancelled, with the error and the stage it came from."""
        if state not in TERMINAL_STATES:
            raise ValueError(f"finish needs one of {TERMINAL_STATES}, got {state!r}")
        done = {"percent": 100.0} if state == "succeeded" else {}
        now = self._clock()
        return self._transition(
            job_id,
            ("running",),
            now,
            state=state,
            error=error,
            error_stage=error_stage,
            finished_at=now,
            **done,
        )

    def request_cancel(self, job_id: str) -> bool:
        """Cancel a job not yet running at once, or ask its worker to stop (`cancel_requested`).

        False if the job is finished or does not exist.
        """
        now = self._clock()
        with self._begin() as session:
            if self._move(
                session,
                job_id,
                ("uploading", "queued"),
                state="cancelled",
                finished_at=now,
                updated_at=now,
            ):
                return True
            # Checked second: a job claimed in between is running by now.
            return self._move(session, job_id, ("running",), cancel_requested=True, updated_at=now)

    def restart(self, job_id: str, from_stage: str | None = None) -> bool:
        """A finished job -> queued again, from `from_stage` (None: resume where it can)."""
        now = self._clock()
        return self._transition(
            job_id,
            TERMINAL_STATES,
            now,
            state="queued",
            restart_from=from_stage,
            error=None,
            error_stage=None,
            cancel_requested=False,
            stage=None,
            percent=0.0,
            queued_at=now,
            started_at=None,
            finished_at=None,
            worker_id=None,
            driver_id=None,
        )

    def requeue_stale(self, older_than_s: float, keep_cluster_drivers: bool = False) -> list[str]:
        """Running jobs whose heartbeat is older than `older_than_s` seconds -> queued.

        Returns the requeued ids, which keep their place in the queue (their `queued_at`) so a
        driver resumes them first. A stale job whose cancel was requested is cancelled instead.
        With `keep_cluster_drivers`, jobs whose driver runs on the cluster are left to `adopt`:
        their driver may well be alive, and a second one must not start beside it.
        """
        now = self._clock()
        stale = [Job.heartbeat_at < now - timedelta(seconds=older_than_s)]
        if keep_cluster_drivers:
            stale.append(Job.driver_id.is_(None))
        return self._requeue_running(now, *stale)

    def requeue(self, job_id: str) -> bool:
        """running -> queued now (its driver was stopped on purpose), as `requeue_stale` does."""
        return self._requeue_running(self._clock(), Job.id == job_id) == [job_id]

    def _requeue_running(self, now: datetime, *where: Any) -> list[str]:
        running = [Job.state == "running", *where]
        with self._begin() as session:
            session.execute(
                update(Job)
                .where(*running, Job.cancel_requested.is_(True))
                .values(state="cancelled", finished_at=now, updated_at=now)
                .execution_options(synchronize_session=False)
            )
            requeued = session.scalars(
                update(Job)
                .where(*running)
                .values(state="queued", worker_id=None, driver_id=None, updated_at=now)
                .returning(Job.id)
                .execution_options(synchronize_session=False)
            )
            return sorted(requeued)

    def cancel_requested(self, job_id: str) -> bool:
        """Whether the job's worker has been asked to stop (False for an unknown job)."""
        query = select(Job.cancel_requested).where(Job.id == job_id)
        with self._begin() as session:
            return bool(session.scalar(query))


def _checked_state(state: str) -> str:
    if state not in STATES:
        raise ConfigError(f"unknown job state {state!r}; use one of {', '.join(STATES)}")
    return state


def _check_job_args(method: str, overrides: list[str]) -> None:
    if method not in METHODS:
        raise ConfigError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")
    malformed = [item for item in overrides if "=" not in item]
    if malformed:
        raise ConfigError(f"overrides must be key=value, got {malformed}")

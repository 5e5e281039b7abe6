"""The job database on SQLite (a temporary file) and PostgreSQL (a throwaway database).

PostgreSQL is the local server at 127.0.0.1:5432 (`KILN_TEST_POSTGRES_URL` overrides it). The
run creates its own database `kiln_test_<random>` through the `test` database and drops it at
the end, so parallel runs never share tables; each test makes and drops the schema. Without a
server the PostgreSQL cases skip, and fail under CI, where a missing server is a broken set-up.
"""

import hashlib
import os
import threading
import uuid
from datetime import UTC, datetime, timedelta

import pytest
from sqlalchemy import create_engine, func, select, text, update
from sqlalchemy.engine import make_url

from pipeline.errors import ConfigError
from services.job_database import (
    JobNotFound,
    JobRepository,
    JobStateError,
    UploadNotFound,
    create_schema,
    make_engine,
)
from services.job_models import STATES, ApiKey, Base, Job, JobFile
from tests.conftest import unavailable

POSTGRES_URLS = (
    "postgresql+psycopg://postgres@127.0.0.1:5432/test",
    "postgresql+psycopg://root@127.0.0.1:5432/test",
)


class TickingClock:
    """A UTC clock that moves 1 s per reading (so creation order is time order) or on demand."""

    def __init__(self):
        self.now = datetime(2026, 1, 1, tzinfo=UTC)
        self._lock = threading.Lock()

    def __call__(self) -> datetime:
        with self._lock:
            self.now += timedelta(seconds=1)
            return self.now

    def advance(self, seconds: float) -> None:
        with self._lock:
            self.now += timedelta(seconds=seconds)


def _reachable(url: str) -> bool:
    try:
        engine = create_engine(url, connect_args={"connect_timeout": 3})
        with engine.connect():
            pass
    except Exception:  # no driver, no server, no such role: not this one
        return False
    engine.dispose()
    return True


def _postgres_admin_url() -> str | None:
    override = os.environ.get("KILN_TEST_POSTGRES_URL")
    return next(
        (url for url in ([override] if override else POSTGRES_URLS) if _reachable(url)), None
    )


@pytest.fixture(scope="session")
def postgres_url():
    admin_url = _postgres_admin_url()
    if admin_url is None:
        tried = os.environ.get("KILN_TEST_POSTGRES_URL") or " or ".join(POSTGRES_URLS)
        unavailable(f"no PostgreSQL server at {tried}")
    name = f"kiln_test_{uuid.uuid4().hex[:12]}"
    admin = create_engine(admin_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as connection:
        connection.execute(text(f'CREATE DATABASE "{name}"'))
    try:
        yield make_url(admin_url).set(database=name).render_as_string(hide_password=False)
    finally:
        with admin.connect() as connection:
            connection.execute(text(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))
        admin.dispose()


@pytest.fixture(params=["sqlite", "postgresql"])
def engine(request, tmp_path):
    if request.param == "sqlite":
        url = f"sqlite:///{tmp_path / 'jobs.db'}"
    else:
        url = request.getfixturevalue("postgres_url")
    engine = make_engine(url)
    create_schema(engine)
    yield engine
    Base.metadata.drop_all(engine)
    with engine.begin() as connection:  # the next test migrates the database afresh
        connection.execute(text("DROP TABLE alembic_version"))
    engine.dispose()


@pytest.fixture()
def clock():
    return TickingClock()


@pytest.fixture()
def repo(engine, clock):
    return JobRepository(engine, clock=clock)


@pytest.fixture()
def key(repo):
    return repo.create_key("alice")[0]


def new_job(repo, key, **kwargs):
    return repo.create_job(key.id, "bakedsdf", "tiny", ["field.steps=10"], **kwargs)


@pytest.fixture()
def job_in(repo, key, engine):
    """Makes a fresh job of `key`'s in a given state, through the public transitions."""

    earliest = [datetime(2000, 1, 1, tzinfo=UTC)]

    def make(state):
        job = new_job(repo, key)
        if state == "cancelled":
            assert repo.request_cancel(job.id)
        elif state != "uploading":
            assert repo.commit(job.id)
        if state in ("running", "succeeded", "failed"):
            # First in the queue, so claim_next takes this job and leaves others queued.
            earliest[0] -= timedelta(seconds=1)
            with engine.begin() as connection:
                connection.execute(
                    update(Job.__table__).where(Job.id == job.id).values(queued_at=earliest[0])
                )
            assert repo.claim_next("w").id == job.id
        if state in ("succeeded", "failed"):
            assert repo.finish(job.id, state, error="boom" if state == "failed" else None)
        return repo.job(job.id)

    return make


# Keys


def test_key_authenticates_with_its_token_only(repo):
    key, token = repo.create_key("alice", admin=True)
    assert token.startswith("kiln_") and len(token) > 40
    assert repo.authenticate(token) == key
    assert key.admin and key.prefix == token[:8] and key.name == "alice"
    assert repo.authenticate(token + "x") is None
    assert repo.authenticate("kiln_" + "A" * 43) is None
    assert repo.authenticate("") is None


def test_only_the_tokens_hash_is_stored(repo, engine):
    _, token = repo.create_key("alice")
    with engine.connect() as connection:
        rows = connection.execute(select(ApiKey.__table__)).all()
    assert len(rows) == 1
    assert rows[0].token_hash == hashlib.sha256(token.encode()).hexdigest()
    assert all(token not in str(value) for value in rows[0])


# Jobs


def test_another_keys_job_is_none_but_admin_sees_it(repo, key):
    job = new_job(repo, key)
    bob, _ = repo.create_key("bob")
    admin, _ = repo.create_key("root", admin=True)
    assert repo.get_job(job.id, key) == job
    assert repo.get_job(job.id, bob) is None
    assert repo.get_job(job.id, admin) == job
    assert repo.get_job("nope", admin) is None


def test_new_job_is_uploading_with_utc_times(repo, key, clock):
    job = new_job(repo, key)
    assert job.state == "uploading" and job.method == "bakedsdf" and job.preset == "tiny"
    assert job.overrides == ("field.steps=10",)
    assert job.attempts == 0 and job.upload_bytes == 0 and not job.cancel_requested
    assert job.created_at.tzinfo is UTC and job.created_at == clock.now
    assert repo.job(job.id) == job


def test_bad_method_or_override_is_a_config_error(repo, key):
    with pytest.raises(ConfigError, match="unknown method"):
        repo.create_job(key.id, "nerf", "tiny", [])
    with pytest.raises(ConfigError, match="key=value"):
        repo.create_job(key.id, "bog", "tiny", ["steps"])


def test_concurrent_requests_with_one_idempotency_key_make_one_job(repo, key):
    threads_count = 6
    start = threading.Barrier(threads_count)
    made: list[str] = []

    def request() -> None:
        start.wait()
        made.append(new_job(repo, key, idempotency_key="req-1").id)

    threads = [threading.Thread(target=request) for _ in range(threads_count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert len(made) == threads_count and len(set(made)) == 1
    assert repo.list_jobs(key)[1] == 1


def test_same_idempotency_key_gives_the_same_job(repo, key):
    bob, _ = repo.create_key("bob")
    first = new_job(repo, key, idempotency_key="req-1")
    assert new_job(repo, key, idempotency_key="req-1") == first
    assert new_job(repo, key, idempotency_key="req-2").id != first.id
    assert new_job(repo, bob, idempotency_key="req-1").id != first.id
    assert new_job(repo, key).id != new_job(repo, key).id
    assert repo.list_jobs(key)[1] == 4


def test_list_jobs_pages_newest_first_with_filter_and_total(repo, key):
    bob, _ = repo.create_key("bob")
    admin, _ = repo.create_key("root", admin=True)
    mine = [new_job(repo, key).id for _ in range(7)]
    new_job(repo, bob)
    for job_id in mine[:2]:
        repo.commit(job_id)
    newest_first = mine[::-1]

    page, total = repo.list_jobs(key, offset=0, limit=3)
    assert [job.id for job in page] == newest_first[:3] and total == 7
    page, total = repo.list_jobs(key, offset=6, limit=3)
    assert [job.id for job in page] == newest_first[6:] and total == 7
    page, total = repo.list_jobs(key, state="queued")
    assert [job.id for job in page] == [mine[1], mine[0]] and total == 2
    assert repo.list_jobs(key, state="running") == ([], 0)
    assert repo.list_jobs(admin)[1] == 8
    with pytest.raises(ConfigError):
        repo.list_jobs(key, state="done")


def test_counts_by_state_lists_every_state(repo, key, job_in):
    for state in ("queued", "queued", "failed"):
        job_in(state)
    counts = repo.counts_by_state()
    assert list(counts) == list(STATES)
    assert counts["queued"] == 2 and counts["failed"] == 1 and counts["uploading"] == 0


# Files


def test_replacing_a_file_adjusts_the_totals(repo, key):
    job = new_job(repo, key)
    repo.add_file(job.id, "a.jpg", 10, "aa")
    repo.add_file(job.id, "b.jpg", 20, "bb")
    assert (repo.job(job.id).upload_bytes, repo.job(job.id).upload_files) == (30, 2)
    replaced = repo.add_file(job.id, "a.jpg", 5, "cc")
    assert replaced.size == 5 and replaced.sha256 == "cc" and replaced.uploaded_at.tzinfo is UTC
    assert (repo.job(job.id).upload_bytes, repo.job(job.id).upload_files) == (25, 2)
    assert [(f.name, f.size, f.sha256) for f in repo.files(job.id)] == [
        ("a.jpg", 5, "cc"),
        ("b.jpg", 20, "bb"),
    ]


def test_files_are_added_only_while_uploading(repo, key, job_in):
    job = job_in("queued")
    with pytest.raises(JobStateError, match="queued"):
        repo.add_file(job.id, "a.jpg", 1, "aa")
    with pytest.raises(JobNotFound):
        repo.add_file("nope", "a.jpg", 1, "aa")
    assert repo.files(job.id) == []


def test_delete_job_cascades_to_its_files(repo, key, engine):
    job, other = new_job(repo, key), new_job(repo, key)
    repo.add_file(job.id, "a.jpg", 1, "aa")
    repo.add_file(other.id, "a.jpg", 1, "aa")
    assert repo.delete_job(job.id)
    assert repo.job(job.id) is None and repo.files(job.id) == []
    with engine.connect() as connection:
        remaining = connection.scalar(select(func.count()).select_from(JobFile.__table__))
    assert remaining == 1
    assert not repo.delete_job(job.id)


# State changes: each is allowed from these states and refused (False, nothing changed) otherwise.

ALLOWED_FROM = {
    "commit": {"uploading"},
    "heartbeat": {"running"},
    "set_progress": {"running"},
    "finish": {"running"},
    "request_cancel": {"uploading", "queued", "running"},
    "requeue": {"running"},
    "restart": {"succeeded", "failed", "cancelled"},
}
CALLS = {
    "commit": lambda repo, job_id: repo.commit(job_id),
    "heartbeat": lambda repo, job_id: repo.heartbeat(job_id),
    "set_progress": lambda repo, job_id: repo.set_progress(job_id, "field", 40.0),
    "finish": lambda repo, job_id: repo.finish(job_id, "failed", "diverged", "field"),
    "request_cancel": lambda repo, job_id: repo.request_cancel(job_id),
    "requeue": lambda repo, job_id: repo.requeue(job_id),
    "restart": lambda repo, job_id: repo.restart(job_id, from_stage="mesh"),
}


@pytest.mark.parametrize("operation", sorted(ALLOWED_FROM))
def test_transition_is_refused_outside_its_states(repo, key, operation, job_in):
    for state in STATES:
        before = job_in(state)
        happened = CALLS[operation](repo, before.id)
        assert happened == (state in ALLOWED_FROM[operation]), (operation, state)
        if not happened:
            assert repo.job(before.id) == before, (operation, state)
    assert not CALLS[operation](repo, "nope")


def test_commit_queues(repo, key, clock):
    job = new_job(repo, key)
    assert repo.commit(job.id)
    job = repo.job(job.id)
    assert job.state == "queued" and job.queued_at == clock.now


def test_progress_and_finish_are_recorded(repo, key, clock, job_in):
    job = job_in("running")
    assert repo.set_progress(job.id, "field", 40.0)
    job = repo.job(job.id)
    assert (job.stage, job.percent, job.heartbeat_at) == ("field", 40.0, clock.now)
    with pytest.raises(ValueError):
        repo.set_progress(job.id, "field", 140.0)
    with pytest.raises(ValueError):
        repo.finish(job.id, "queued")
    assert repo.finish(job.id, "failed", error="diverged", error_stage="field")
    job = repo.job(job.id)
    assert (job.state, job.error, job.error_stage) == ("failed", "diverged", "field")
    assert job.finished_at == clock.now


def test_cancel_is_immediate_before_running_and_requested_while_running(repo, key, job_in):
    queued, running = job_in("queued"), job_in("running")
    assert repo.request_cancel(queued.id) and repo.request_cancel(running.id)
    queued, running = repo.job(queued.id), repo.job(running.id)
    assert queued.state == "cancelled" and queued.finished_at is not None
    assert running.state == "running" and running.cancel_requested
    assert repo.finish(running.id, "cancelled")
    assert repo.job(running.id).state == "cancelled"


def test_restart_requeues_from_a_stage_and_clears_the_error(repo, key, job_in):
    job = job_in("failed")
    assert repo.restart(job.id, from_stage="mesh")
    job = repo.job(job.id)
    assert (job.state, job.restart_from, job.error, job.error_stage) == (
        "queued",
        "mesh",
        None,
        None,
    )
    assert job.finished_at is None
    claimed = repo.claim_next("w2")
    assert claimed.id == job.id and claimed.attempts == 2 and claimed.worker_id == "w2"


def test_claim_next_takes_the_oldest_queued_job(repo, key, clock):
    jobs = [new_job(repo, key) for _ in range(3)]
    for job in (jobs[1], jobs[0], jobs[2]):
        repo.commit(job.id)
    claimed = [repo.claim_next("w") for _ in range(3)]
    assert [job.id for job in claimed] == [jobs[1].id, jobs[0].id, jobs[2].id]
    assert all(job.state == "running" and job.attempts == 1 for job in claimed)
    assert claimed[-1].started_at == claimed[-1].heartbeat_at == clock.now
    assert repo.claim_next("w") is None


def test_concurrent_claims_take_each_job_exactly_once(repo, key, job_in):
    queued = {job_in("queued").id for _ in range(5)}
    threads_count = 8
    start = threading.Barrier(threads_count)
    claims: list[str] = []
    errors: list[BaseException] = []

    def claimer(worker: int) -> None:
        try:
            start.wait()
            while (job := repo.claim_next(f"w{worker}")) is not None:
                claims.append(job.id)
        except Exception as error:  # reported below, with the thread's error
            errors.append(error)

    threads = [threading.Thread(target=claimer, args=(n,)) for n in range(threads_count)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(timeout=60)
    assert not errors
    assert sorted(claims) == sorted(queued)
    assert all(repo.job(job_id).attempts == 1 for job_id in queued)


def test_requeue_stale_requeues_silent_jobs_and_cancels_those_asked_to_stop(
    repo, key, clock, job_in
):
    silent, alive, stopping = (job_in("running") for _ in range(3))
    repo.request_cancel(stopping.id)
    clock.advance(120)
    repo.heartbeat(alive.id)
    assert repo.requeue_stale(60) == [silent.id]
    assert repo.job(silent.id).state == "queued" and repo.job(alive.id).state == "running"
    assert repo.job(stopping.id).state == "cancelled"
    assert repo.requeue_stale(60) == []
    assert repo.claim_next("w2").id == silent.id


def test_cluster_drivers_are_released_and_adopted_not_requeued(repo, clock, job_in):
    cluster, local, followed = (job_in("running") for _ in range(3))
    assert repo.set_driver(cluster.id, "kiln-a-1") and repo.set_driver(followed.id, "kiln-c-1")
    assert not repo.release(local.id)  # no cluster driver: nothing runs on without its owner
    assert repo.release(cluster.id) and repo.job(cluster.id).worker_id is None
    assert [job.id for job in repo.adopt("w2", 60)] == [cluster.id]  # released: at once
    assert repo.adopt("w3", 60) == []  # taken, and followed's dispatcher is not silent yet
    clock.advance(120)
    repo.heartbeat(cluster.id)
    # Silent: the local driver's job is requeued, the cluster driver's is left for adopt.
    assert repo.requeue_stale(60, keep_cluster_drivers=True) == [local.id]
    adopted = repo.adopt("w3", 60)
    assert [(job.id, job.worker_id, job.driver_id) for job in adopted] == [
        (followed.id, "w3", "kiln-c-1")
    ]
    assert repo.requeue(cluster.id) and repo.job(cluster.id).driver_id is None
    assert {repo.claim_next("w4").id, repo.claim_next("w5").id} == {local.id, cluster.id}
    assert repo.job(cluster.id).driver_id is None  # its next run submits a new Ray job


def test_requeue_puts_one_running_job_back_in_the_queue(repo, job_in):
    running, other = job_in("running"), job_in("running")
    assert not repo.cancel_requested(running.id)
    assert repo.requeue(running.id)
    assert repo.job(running.id).state == "queued" and repo.job(other.id).state == "running"
    assert not repo.requeue(running.id)
    assert repo.request_cancel(other.id) and repo.cancel_requested(other.id)
    assert not repo.requeue(other.id)
    assert repo.job(other.id).state == "cancelled"
    assert not repo.cancel_requested("nope")


def test_sqlite_engine_uses_wal_foreign_keys_and_a_busy_timeout(tmp_path):
    engine = make_engine(f"sqlite:///{tmp_path / 'fresh' / 'jobs.db'}")
    with engine.connect() as connection:
        assert connection.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert connection.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
        assert connection.exec_driver_sql("PRAGMA busy_timeout").scalar() >= 1000
    engine.dispose()


def test_an_upload_resumes_replaces_and_completes_into_a_file(repo, key, engine):
    job = new_job(repo, key)
    upload, replaced = repo.open_upload(job.id, "a.jpg", 100, "1" * 64, 40)
    assert replaced is None and upload.chunks == 3 and upload.missing == (0, 1, 2)
    assert [upload.chunk_length(i) for i in range(3)] == [40, 40, 20]
    repo.add_chunk(upload.id, 2, 20, "c" * 64)
    again = repo.add_chunk(upload.id, 2, 20, "d" * 64)  # a repeated chunk replaces the first
    assert again.received == (2,) and again.missing == (0, 1)
    resumed, replaced = repo.open_upload(job.id, "a.jpg", 100, "1" * 64, 999)
    assert (resumed.id, resumed.chunk_size, resumed.received, replaced) == (
        upload.id,
        40,
        (2,),
        None,
    )
    other, replaced = repo.open_upload(job.id, "a.jpg", 100, "2" * 64, 50)
    assert replaced == upload.id and other.received == () and other.chunks == 2
    assert repo.upload(job.id, upload.id) is None and repo.upload("other", other.id) is None
    with engine.connect() as connection:  # the replaced upload's chunks went with it
        assert connection.execute(text("SELECT count(*) FROM upload_chunks")).scalar() == 0
    for index in range(2):
        repo.add_chunk(other.id, index, 50, "e" * 64)
    stored = repo.complete_upload(other.id)
    assert (stored.name, stored.size, stored.sha256) == ("a.jpg", 100, "2" * 64)
    assert repo.uploads(job.id) == [] and repo.job(job.id).upload_bytes == 100
    with pytest.raises(UploadNotFound, match="in progress"):
        repo.add_chunk(other.id, 0, 50, "e" * 64)


def test_uploads_are_refused_once_committed_and_go_with_the_job(repo, key, job_in):
    job = job_in("queued")
    with pytest.raises(JobStateError, match="queued"):
        repo.open_upload(job.id, "a.jpg", 10, "1" * 64, 16384)
    open_job = new_job(repo, key)
    upload, _ = repo.open_upload(open_job.id, "a.jpg", 10, "1" * 64, 16384)
    repo.add_chunk(upload.id, 0, 10, "1" * 64)
    assert repo.request_cancel(open_job.id)
    with pytest.raises(JobStateError, match="cancelled"):
        repo.add_chunk(upload.id, 0, 10, "1" * 64)
    assert repo.delete_job(open_job.id)
    assert repo.upload(open_job.id, upload.id) is None

"""`/v1/jobs`: create, upload, commit, status, list, cancel, restart, delete, time table,
artifacts. Thin handlers: the work is in the repository, photo_uploads and the dispatcher."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Query, Request, Response, UploadFile
from fastapi.responses import PlainTextResponse, RedirectResponse, StreamingResponse

from pipeline.config import resolve
from pipeline.errors import ArtifactNotFound, InputError
from services.api.deps import CurrentKey, OwnedJob, RepositoryDep, SettingsDep, StoreDep
from services.api.schemas import (
    REFUSALS,
    ArtifactPublic,
    FilePublic,
    JobCreate,
    JobPublic,
    JobsPublic,
    JobState,
    UploadPublic,
)
from services.job_database import JobRecord, JobRepository
from services.photo_uploads import (
    StoredFile,
    UploadRefused,
    job_limit_refusal,
    store_photo,
    store_zip,
)
from services.settings import Settings
from workers.artifact_store import ArtifactStore, check_key
from workers.stage_manifest import job_key, job_prefix
from workers.stage_names import STAGE_NAMES
from workers.stage_timings import HEADERS, format_notes, format_rows
from workers.stages.ingest import seal_upload

router = APIRouter(prefix="/v1/jobs", tags=["jobs"], responses=REFUSALS)
FINISHED = ("succeeded", "failed", "cancelled")
MAX_OFFSET = 1 << 31  # past it a database integer overflows; no one has that many jobs


def public(job: JobRecord) -> JobPublic:
    base = f"/v1/jobs/{job.id}"
    links = {"self": base, "artifacts": f"{base}/artifacts", "timings": f"{base}/timings"}
    if job.state == "succeeded":
        links["scene"] = f"{base}/artifacts/export/scene.glb.gz"
        links["viewer"] = f"{base}/viewer"
    return JobPublic(
        **{name: getattr(job, name) for name in JobPublic.model_fields if name != "links"},
        links=links,
    )


@router.post("", status_code=201, response_model=JobPublic)
def create_job(body: JobCreate, key: CurrentKey, repository: RepositoryDep) -> JobPublic:
    try:  # the configuration is checked now, not when the job runs
        resolve(body.preset, method=body.method, assignments=body.overrides)
    except InputError as err:
        raise HTTPException(422, str(err)) from None
    job = repository.create_job(
        key.id, body.method, body.preset, body.overrides, body.idempotency_key
    )
    return public(job)


@router.get("", response_model=JobsPublic)
def list_jobs(
    key: CurrentKey,
    repository: RepositoryDep,
    state: JobState | None = None,
    offset: Annotated[int, Query(ge=0, le=MAX_OFFSET)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> JobsPublic:
    jobs, total = repository.list_jobs(key, state=state, offset=offset, limit=limit)
    return JobsPublic(jobs=[public(j) for j in jobs], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job: OwnedJob) -> JobPublic:
    return public(job)


@router.get("/{job_id}/files", response_model=list[FilePublic])
def list_files(job: OwnedJob, repository: RepositoryDep) -> list[FilePublic]:
    """The photos uploaded so far, with their sizes and sha256 (a client resuming an upload
    skips those it holds too)."""
    return [FilePublic(name=f.name, size=f.size, sha256=f.sha256) for f in repository.files(job.id)]


@router.put("/{job_id}/files", response_model=UploadPublic)
def upload_files(
    job: OwnedJob,
    files: list[UploadFile],
    request: Request,
    repository: RepositoryDep,
    store: StoreDep,
    settings: SettingsDep,
) -> UploadPublic:
    """Photos as multipart `files` (one or many; a `.zip` is unpacked). A file of a name
    already uploaded replaces it. For large or many files, `/uploads` (chunked, resumable)."""
    if job.state != "uploading":
        raise HTTPException(409, f"job {job.id} is {job.state}: uploads are closed once committed")
    stored = []
    try:
        for upload in files:
            name = upload.filename or "upload"
            if name.lower().endswith(".zip"):
                stored += store_zip(store, job.id, upload.file, settings)
            else:
                stored.append(store_photo(store, job.id, name, upload.file, settings))
    except UploadRefused as err:
        for done in stored:
            store.delete(job_key(job.id, f"upload/{done.name}"))
        raise HTTPException(err.status, str(err)) from None
    record_stored(job.id, stored, repository, store, settings)
    request.app.state.metrics.upload_bytes.labels(via="multipart").inc(sum(s.size for s in stored))
    updated = repository.job(job.id)
    return UploadPublic(
        stored=[FilePublic(name=s.name, size=s.size, sha256=s.sha256) for s in stored],
        upload_files=updated.upload_files,
        upload_bytes=updated.upload_bytes,
    )


def record_stored(
    job_id: str,
    stored: list[StoredFile],
    repository: JobRepository,
    store: ArtifactStore,
    settings: Settings,
) -> None:
    """Record files just stored under `upload/` as the job's, or, past a job limit, refuse
    them (413) and delete those that were new. A name they replaced already holds the new
    photo in the store, so its record follows it."""
    previous = {f.name: f.size for f in repository.files(job_id)}
    refusal = job_limit_refusal(previous, {s.name: s.size for s in stored}, settings)
    for done in stored:
        if not refusal or done.name in previous:
            repository.add_file(job_id, done.name, done.size, done.sha256)
        else:
            store.delete(job_key(job_id, f"upload/{done.name}"))
    if refusal:
        raise HTTPException(413, refusal)


@router.post("/{job_id}/commit", response_model=JobPublic)
def commit_job(job: OwnedJob, repository: RepositoryDep, store: StoreDep) -> JobPublic:
    """Close the upload and queue the job."""
    if job.state != "uploading":
        raise HTTPException(409, f"job {job.id} is {job.state}, not uploading")
    if pending := repository.uploads(job.id):
        names = ", ".join(upload.name for upload in pending)
        raise HTTPException(
            409,
            f"{len(pending)} chunked upload(s) are not complete ({names}): complete them, or "
            f"DELETE /v1/jobs/{job.id}/uploads/<id> to leave them out",
        )
    names = {f.name for f in repository.files(job.id)}
    if len(names) < 3 and "transforms.json" not in names:
        raise HTTPException(422, f"only {len(names)} photo(s) uploaded; Kiln needs at least 3")
    seal_upload(store, job.id)
    if not repository.commit(job.id):
        raise HTTPException(409, f"job {job.id} was committed already")
    return public(repository.job(job.id))


@router.post("/{job_id}/cancel", response_model=JobPublic)
def cancel_job(job: OwnedJob, request: Request, repository: RepositoryDep) -> JobPublic:
    if job.state in FINISHED:
        raise HTTPException(409, f"job {job.id} has {job.state}: nothing to cancel")
    repository.request_cancel(job.id)
    request.app.state.dispatcher_cancel(job.id)
    return public(repository.job(job.id))


@router.post("/{job_id}/restart", response_model=JobPublic)
def restart_job(
    job: OwnedJob, repository: RepositoryDep, from_stage: str | None = None
) -> JobPublic:
    """Queue a finished job again; `from_stage` re-runs that stage and every later one."""
    if from_stage is not None:
        names = STAGE_NAMES[job.method]
        if from_stage not in names:
            raise HTTPException(422, f"no stage {from_stage!r}; stages: {', '.join(names)}")
    if not repository.restart(job.id, from_stage):
        raise HTTPException(409, f"job {job.id} is {job.state}; only finished jobs restart")
    return public(repository.job(job.id))


@router.delete("/{job_id}", status_code=204)
def delete_job(job: OwnedJob, request: Request, repository: RepositoryDep, store: StoreDep):
    if job.state == "running":
        repository.request_cancel(job.id)
        request.app.state.dispatcher_cancel(job.id)
    store.delete_prefix(job_prefix(job.id))
    repository.delete_job(job.id)
    return Response(status_code=204)


@router.get("/{job_id}/timings")
def timings(job: OwnedJob, store: StoreDep, format: str = "json"):
    """The per-stage time table (BOG Table 10's form); `?format=md` for Markdown."""
    try:
        table = store.get_json(job_key(job.id, "report/timings.json"))
    except ArtifactNotFound:
        raise HTTPException(404, f"job {job.id} has no time table yet ({job.state})") from None
    if format == "md":
        lines = ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
        lines += ["| " + " | ".join(row) + " |" for row in format_rows(table)]
        lines += ["", *format_notes(table)]
        return PlainTextResponse("\n".join(lines) + "\n", media_type="text/markdown")
    if format != "json":
        raise HTTPException(422, "format must be json or md")
    return table


@router.get("/{job_id}/artifacts", response_model=list[ArtifactPublic])
def list_artifacts(job: OwnedJob, store: StoreDep) -> list[ArtifactPublic]:
    prefix = job_prefix(job.id)
    return [
        ArtifactPublic(key=info.key.removeprefix(prefix), size=info.size)
        for info in store.list(prefix)
    ]


@router.get("/{job_id}/artifacts/{path:path}")
def download_artifact(job: OwnedJob, path: str, store: StoreDep):
    """The artifact, streamed; from S3, a redirect to a presigned URL."""
    try:
        key = check_key(job_key(job.id, path))
    except InputError as err:
        raise HTTPException(422, str(err)) from None
    if not store.exists(key):
        raise HTTPException(404, f"job {job.id} has no artifact {path!r}")
    if (url := store.presigned_url(key)) is not None:
        return RedirectResponse(url, status_code=307)
    name = path.rsplit("/", 1)[-1]
    return StreamingResponse(
        store.open_stream(key),
        media_type="application/octet-stream",
        headers={"Content-Disposition": f'attachment; filename="{name}"'},
    )

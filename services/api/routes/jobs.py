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
    ArtifactPublic,
    FilePublic,
    JobCreate,
    JobPublic,
    JobsPublic,
    JobState,
    UploadPublic,
)
from services.job_database import JobRecord
from services.photo_uploads import UploadRefused, store_photo, store_zip
from workers.artifact_store import check_key
from workers.stage_manifest import job_key, job_prefix
from workers.stage_names import STAGE_NAMES
from workers.stage_timings import HEADERS, format_notes, format_rows
from workers.stages.ingest import seal_upload

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])
FINISHED = ("succeeded", "failed", "cancelled")


def public(job: JobRecord) -> JobPublic:
    base = f"/v1/jobs/{job.id}"
    links = {"self": base, "artifacts": f"{base}/artifacts", "timings": f"{base}/timings"}
    if job.state == "succeeded":
        links["scene"] = f"{base}/artifacts/export/scene.glb.gz"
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
    offset: Annotated[int, Query(ge=0)] = 0,
    limit: Annotated[int, Query(ge=1, le=200)] = 50,
) -> JobsPublic:
    jobs, total = repository.list_jobs(key, state=state, offset=offset, limit=limit)
    return JobsPublic(jobs=[public(j) for j in jobs], total=total, offset=offset, limit=limit)


@router.get("/{job_id}", response_model=JobPublic)
def get_job(job: OwnedJob) -> JobPublic:
    return public(job)


@router.put("/{job_id}/files", response_model=UploadPublic)
def upload_files(
    job: OwnedJob,
    files: list[UploadFile],
    repository: RepositoryDep,
    store: StoreDep,
    settings: SettingsDep,
) -> UploadPublic:
    """Photos as multipart `files` (one or many; a `.zip` is unpacked). A file of a name
    already uploaded replaces it."""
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
    # Limits on the job as a whole. A refusal drops the names this request added; a name it
    # replaced already holds the new photo in the store, so the record follows it.
    previous = {f.name: f.size for f in repository.files(job.id)}
    after = previous | {s.name: s.size for s in stored}
    refusal = None
    if len(after) > settings.max_images:
        refusal = f"a job takes at most {settings.max_images} photos"
    elif sum(after.values()) > settings.max_upload_bytes:
        refusal = f"the job's upload would pass {settings.max_upload_bytes:,} bytes"
    if refusal:
        for done in stored:
            if done.name in previous:
                repository.add_file(job.id, done.name, done.size, done.sha256)
            else:
                store.delete(job_key(job.id, f"upload/{done.name}"))
        raise HTTPException(413, refusal)
    for done in stored:
        repository.add_file(job.id, done.name, done.size, done.sha256)
    updated = repository.job(job.id)
    return UploadPublic(
        stored=[FilePublic(name=s.name, size=s.size, sha256=s.sha256) for s in stored],
        upload_files=updated.upload_files,
        upload_bytes=updated.upload_bytes,
    )


@router.post("/{job_id}/commit", response_model=JobPublic)
def commit_job(job: OwnedJob, repository: RepositoryDep, store: StoreDep) -> JobPublic:
    """Close the upload and queue the job."""
    if job.state != "uploading":
        raise HTTPException(409, f"job {job.id} is {job.state}, not uploading")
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

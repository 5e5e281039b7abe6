"""`/v1/jobs/{job_id}/uploads`: chunked, resumable uploads, one file each (the protocol is in
`services.chunked_uploads`). Every refusal is a 4xx with a message; a refused chunk or file
leaves nothing of itself in the store."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Header, HTTPException, Path, Request, Response
from starlette.concurrency import run_in_threadpool

from services import chunked_uploads
from services.api.deps import OwnedJob, RepositoryDep, SettingsDep, StoreDep
from services.api.routes.jobs import record_stored
from services.api.schemas import (
    REFUSALS,
    FilePublic,
    UploadCreate,
    UploadPublic,
    UploadSessionPublic,
)
from services.chunked_uploads import DEFAULT_CHUNK_BYTES, assemble, chunk_key, discard
from services.job_database import JobRecord, JobRepository, JobStateError, UploadNotFound
from services.job_models import UploadRecord
from services.photo_uploads import (
    StoredFile,
    UploadRefused,
    check_photo,
    job_limit_refusal,
    safe_name,
    store_zip_file,
)
from workers.stage_manifest import job_key

router = APIRouter(prefix="/v1/jobs/{job_id}/uploads", tags=["uploads"], responses=REFUSALS)


def public(upload: UploadRecord) -> UploadSessionPublic:
    base = f"/v1/jobs/{upload.job_id}/uploads/{upload.id}"
    received = sum(upload.chunk_length(i) for i in upload.received)
    return UploadSessionPublic(
        id=upload.id,
        name=upload.name,
        size=upload.size,
        sha256=upload.sha256,
        chunk_size=upload.chunk_size,
        chunks=upload.chunks,
        received=list(upload.received),
        missing=list(upload.missing),
        received_bytes=received,
        links={"self": base, "chunks": f"{base}/chunks/{{index}}", "complete": f"{base}/complete"},
    )


def _uploading(job: JobRecord) -> None:
    if job.state != "uploading":
        raise HTTPException(409, f"job {job.id} is {job.state}: uploads are closed once committed")


def _owned_upload(job: JobRecord, upload_id: str, repository: JobRepository) -> UploadRecord:
    upload = repository.upload(job.id, upload_id)
    if upload is None:
        raise HTTPException(
            404, f"job {job.id} has no upload {upload_id!r} in progress (completed or abandoned?)"
        )
    return upload


UploadId = Annotated[str, Path(max_length=64)]


@router.post("", status_code=201, response_model=UploadSessionPublic)
def open_upload(
    job: OwnedJob,
    body: UploadCreate,
    response: Response,
    repository: RepositoryDep,
    store: StoreDep,
    settings: SettingsDep,
) -> UploadSessionPublic:
    """Start the chunked upload of one file, or find the one in progress for the same name,
    size and sha256 (200) to continue it."""
    _uploading(job)
    try:
        name = safe_name(body.name)
        chunk_size = body.chunk_size or max(
            min(DEFAULT_CHUNK_BYTES, body.size), chunked_uploads.MIN_CHUNK_BYTES
        )
        chunked_uploads.check_chunk_size(body.size, chunk_size)
    except UploadRefused as err:
        raise HTTPException(err.status, str(err)) from None
    is_zip = name.lower().endswith(".zip")
    limit = settings.max_upload_bytes if is_zip else settings.max_file_bytes
    if body.size > limit:
        raise HTTPException(413, f"{name} is larger than the limit of {limit:,} bytes")
    previous = {f.name: f.size for f in repository.files(job.id)}
    if not is_zip and (refusal := job_limit_refusal(previous, {name: body.size}, settings)):
        raise HTTPException(413, refusal)
    before = {u.id for u in repository.uploads(job.id)}
    upload, replaced = repository.open_upload(
        job.id, name, body.size, body.sha256.lower(), chunk_size
    )
    if replaced:
        discard(store, job.id, replaced)
    if upload.id in before:
        response.status_code = 200
    return public(upload)


@router.get("", response_model=list[UploadSessionPublic])
def list_uploads(job: OwnedJob, repository: RepositoryDep) -> list[UploadSessionPublic]:
    """The job's uploads in progress, each with the chunks it still misses."""
    return [public(upload) for upload in repository.uploads(job.id)]


@router.get("/{upload_id}", response_model=UploadSessionPublic)
def get_upload(job: OwnedJob, upload_id: UploadId, repository: RepositoryDep):
    """Which chunks have arrived and which are `missing`: where to continue."""
    return public(_owned_upload(job, upload_id, repository))


CHUNK_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
    }
}


@router.put(
    "/{upload_id}/chunks/{index}", response_model=UploadSessionPublic, openapi_extra=CHUNK_BODY
)
async def put_chunk(
    job: OwnedJob,
    upload_id: UploadId,
    index: int,
    request: Request,
    repository: RepositoryDep,
    store: StoreDep,
    x_chunk_sha256: Annotated[str | None, Header(pattern="^[0-9a-fA-F]{64}$")] = None,
) -> UploadSessionPublic:
    """One chunk's bytes as the request body (`application/octet-stream`), exactly its length;
    a repeated chunk replaces the earlier copy."""
    _uploading(job)
    upload = await run_in_threadpool(_owned_upload, job, upload_id, repository)
    try:
        expected = chunked_uploads.check_chunk_index(upload, index)
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > expected:
            raise UploadRefused(
                f"chunk {index} must be {expected:,} bytes, the request declares {declared}",
                status=413,
            )
        path, sha256 = await chunked_uploads.spool_chunk(
            request.stream(), expected, index, x_chunk_sha256
        )
    except UploadRefused as err:
        raise HTTPException(err.status, str(err)) from None
    key = chunk_key(job.id, upload.id, index)
    try:
        await run_in_threadpool(store.put_file, key, path)
    finally:
        path.unlink(missing_ok=True)
    try:
        upload = await run_in_threadpool(repository.add_chunk, upload.id, index, expected, sha256)
    except (UploadNotFound, JobStateError) as err:
        # Committed, cancelled, completed or abandoned meanwhile: keep nothing of this chunk.
        await run_in_threadpool(store.delete, key)
        gone = isinstance(err, UploadNotFound)
        raise HTTPException(404 if gone else 409, str(err)) from None
    request.app.state.metrics.upload_bytes.labels(via="chunked").inc(expected)
    return public(upload)


@router.post("/{upload_id}/complete", response_model=UploadPublic)
def complete_upload(
    job: OwnedJob,
    upload_id: UploadId,
    repository: RepositoryDep,
    store: StoreDep,
    settings: SettingsDep,
) -> UploadPublic:
    """Assemble the chunks, check size, sha256, that it is a photo (a `.zip` is unpacked and
    each entry checked, as in `PUT .../files`) and the job's limits, and keep it under
    `upload/`. Missing chunks: 409, naming them. Any other refusal deletes the upload (start
    that file again)."""
    _uploading(job)
    upload = _owned_upload(job, upload_id, repository)
    try:
        path = assemble(store, upload)
    except UploadRefused as err:
        if err.status != 409:
            _abandon(store, repository, upload)
        raise HTTPException(err.status, str(err)) from None
    try:
        if upload.name.lower().endswith(".zip"):
            stored = _keep_zip(job, upload, path, repository, store, settings)
        else:
            stored = [_keep_photo(job, upload, path, repository, store, settings)]
    except UploadRefused as err:
        _abandon(store, repository, upload)
        raise HTTPException(err.status, str(err)) from None
    finally:
        path.unlink(missing_ok=True)
    discard(store, job.id, upload.id)
    updated = repository.job(job.id)
    return UploadPublic(
        stored=[FilePublic(name=s.name, size=s.size, sha256=s.sha256) for s in stored],
        upload_files=updated.upload_files,
        upload_bytes=updated.upload_bytes,
    )


def _keep_photo(job, upload, path, repository, store, settings) -> StoredFile:
    check_photo(path, upload.name)
    previous = {f.name: f.size for f in repository.files(job.id)}
    if refusal := job_limit_refusal(previous, {upload.name: upload.size}, settings):
        raise UploadRefused(refusal, status=413)
    target = job_key(job.id, f"upload/{upload.name}")
    store.put_file(target, path)
    try:
        stored = repository.complete_upload(upload.id)
    except (UploadNotFound, JobStateError) as err:
        # Completed by a concurrent request (which recorded this same file: keep it), or the
        # job was cancelled or deleted meanwhile (keep nothing new).
        recorded = {(f.name, f.sha256) for f in repository.files(job.id)}
        if (upload.name, upload.sha256) not in recorded and upload.name not in previous:
            store.delete(target)
        raise HTTPException(409, str(err)) from None
    return StoredFile(stored.name, stored.size, stored.sha256)


def _keep_zip(job, upload, path, repository, store, settings) -> list[StoredFile]:
    stored = store_zip_file(store, job.id, path, settings)
    try:
        record_stored(job.id, stored, repository, store, settings)
    except HTTPException as err:
        raise UploadRefused(err.detail, status=err.status_code) from None
    repository.close_upload(upload.id)
    return stored


@router.delete("/{upload_id}", status_code=204)
def abandon_upload(job: OwnedJob, upload_id: UploadId, repository: RepositoryDep, store: StoreDep):
    """Give up an upload: its chunks are deleted."""
    _abandon(store, repository, _owned_upload(job, upload_id, repository))
    return Response(status_code=204)


def _abandon(store, repository: JobRepository, upload: UploadRecord) -> None:
    repository.close_upload(upload.id)
    discard(store, upload.job_id, upload.id)

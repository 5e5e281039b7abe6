"""Chunked, resumable uploads of one file each: the store side of `/v1/jobs/{id}/uploads`.

The protocol (NodeODM's init / upload / commit, with tus's "ask where to continue"):

1. `POST /v1/jobs/{id}/uploads` with the file's `name`, `size` (bytes) and `sha256` (hex)
   opens an *upload* cut into `chunks` pieces of `chunk_size` bytes, the last one shorter
   (the client may ask for a chunk size within `MIN_CHUNK_BYTES..MAX_CHUNK_BYTES`; at most
   `MAX_CHUNKS` pieces). Opening it again with the same name, size and sha256 returns the same
   upload and what it has received, so a client that stopped continues where it was; the same
   name with other content replaces it.
2. `PUT .../uploads/{upload}/chunks/{index}` with the chunk's bytes as the body, in any order.
   The body must be exactly that chunk's length (an optional `X-Chunk-SHA256` header is
   checked too); it is spooled to a temporary file (bounded memory), then stored as
   `jobs/<id>/staging/<upload>/<index>` and recorded. A repeated chunk replaces the earlier
   copy: harmless.
3. `GET .../uploads/{upload}` says which chunks are `missing`.
4. `POST .../uploads/{upload}/complete` refuses while chunks are missing (409, naming them);
   else the chunks are streamed in order through a temporary file, hashed, checked against
   the declared size and sha256, decoded by PIL (as every photo is), stored as
   `upload/<name>` and recorded as the job's file; the staging objects are deleted.
   A refusal at this point (checksum, not a photo, a job limit) deletes the upload: the
   client starts that file again. `DELETE .../uploads/{upload}` abandons one.

Staging lives under the job's own prefix, outside `upload/`, so the upload's manifest never
sees a chunk and deleting the job deletes them.
"""

from __future__ import annotations

import hashlib
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path

from services.job_models import UploadRecord
from services.photo_uploads import UploadRefused
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key

MIN_CHUNK_BYTES = 16 << 10
MAX_CHUNK_BYTES = 64 << 20
DEFAULT_CHUNK_BYTES = 8 << 20
MAX_CHUNKS = 10_000
STAGING = "staging"


def staging_prefix(job_id: str, upload_id: str) -> str:
    return job_key(job_id, f"{STAGING}/{upload_id}/")


def chunk_key(job_id: str, upload_id: str, index: int) -> str:
    return job_key(job_id, f"{STAGING}/{upload_id}/{index:06d}")


def check_chunk_size(size: int, chunk_size: int) -> None:
    """Refuse a chunk size outside the limits or one that cuts `size` into too many pieces."""
    if not MIN_CHUNK_BYTES <= chunk_size <= MAX_CHUNK_BYTES:
        raise UploadRefused(
            f"chunk_size must be within {MIN_CHUNK_BYTES:,}..{MAX_CHUNK_BYTES:,} bytes, "
            f"got {chunk_size:,}"
        )
    if -(-size // chunk_size) > MAX_CHUNKS:
        raise UploadRefused(
            f"{size:,} bytes in chunks of {chunk_size:,} is more than {MAX_CHUNKS:,} chunks; "
            "use larger chunks"
        )


def check_chunk_index(upload: UploadRecord, index: int) -> int:
    """The number of bytes chunk `index` must hold; refuses an index outside the upload."""
    if not 0 <= index < upload.chunks:
        raise UploadRefused(
            f"chunk {index} is outside this upload, whose chunks are 0..{upload.chunks - 1}"
        )
    return upload.chunk_length(index)


async def spool_chunk(
    body: AsyncIterator[bytes], expected: int, index: int, sha256: str | None
) -> tuple[Path, str]:
    """Write a request body to a temporary file, refusing it as soon as it passes `expected`
    bytes, or if it ends short or does not hash to `sha256` (when given): (path, sha256 hex).
    The caller deletes the file."""
    digest, size = hashlib.sha256(), 0
    handle = tempfile.NamedTemporaryFile(prefix="kiln-chunk-", delete=False)
    path = Path(handle.name)
    try:
        with handle:
            async for piece in body:
                size += len(piece)
                if size > expected:
                    raise UploadRefused(
                        f"chunk {index} must be {expected:,} bytes; more arrived", status=413
                    )
                digest.update(piece)
                handle.write(piece)
        if size != expected:
            raise UploadRefused(f"chunk {index} must be {expected:,} bytes, got {size:,}")
        if sha256 is not None and digest.hexdigest() != sha256.lower():
            raise UploadRefused(
                f"chunk {index} has sha256 {digest.hexdigest()}, not the {sha256} its "
                "X-Chunk-SHA256 header gave: it was damaged on the way; send it again"
            )
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, digest.hexdigest()


def assemble(store: ArtifactStore, upload: UploadRecord) -> Path:
    """The upload's chunks in order, streamed into one temporary file and checked against the
    declared size and sha256 (`UploadRefused` if they differ). The caller deletes the file."""
    if upload.missing:
        raise UploadRefused(
            f"{upload.name}: {len(upload.missing)} of {upload.chunks} chunks are missing "
            f"({_indices(upload.missing)}); PUT them, then complete again",
            status=409,
        )
    digest, size = hashlib.sha256(), 0
    handle = tempfile.NamedTemporaryFile(prefix="kiln-assembled-", delete=False)
    path = Path(handle.name)
    try:
        with handle:
            for index in range(upload.chunks):
                for piece in store.open_stream(chunk_key(upload.job_id, upload.id, index)):
                    size += len(piece)
                    digest.update(piece)
                    handle.write(piece)
        if size != upload.size:
            raise UploadRefused(
                f"{upload.name}: the chunks hold {size:,} bytes, not the {upload.size:,} "
                "declared; upload the file again"
            )
        if digest.hexdigest() != upload.sha256:
            raise UploadRefused(
                f"{upload.name}: the chunks' sha256 is {digest.hexdigest()}, not the "
                f"{upload.sha256} declared; upload the file again"
            )
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path


def discard(store: ArtifactStore, job_id: str, upload_id: str) -> None:
    """Delete an upload's staged chunks."""
    store.delete_prefix(staging_prefix(job_id, upload_id))


def _indices(indices: tuple[int, ...], shown: int = 20) -> str:
    text = ", ".join(map(str, indices[:shown]))
    return text + (f", ... ({len(indices) - shown} more)" if len(indices) > shown else "")

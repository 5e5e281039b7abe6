"""Uploaded photos into a job's `upload/` folder of the artifact store, checked on the way.

A photo streams through a temporary file in bounded chunks (never whole in memory), counted
against `Settings.max_file_bytes` as it arrives and hashed (sha256); it is kept only if PIL can
decode it (whatever its extension says), then copied to `jobs/<id>/upload/<name>`. A zip is
spooled the same way and read entry by entry: entries with absolute or `..` paths, symbolic
links, more than `max_file_bytes` uncompressed or a compression ratio above `max_zip_ratio` (a
zip bomb) refuse the whole archive before anything of it is stored. Folders inside a zip are
flattened; two entries with one name become `name`, `name-2`, ... A refused upload leaves
nothing behind. `transforms.json` (a posed NeRF dataset) is taken as it is.
"""

from __future__ import annotations

import hashlib
import re
import stat
import tempfile
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path, PurePosixPath
from typing import BinaryIO

from PIL import Image, UnidentifiedImageError

from pipeline.errors import InputError
from services.settings import Settings
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key

CHUNK = 1 << 20
TRANSFORMS = "transforms.json"
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


class UploadRefused(InputError):
    """An upload the service will not keep; the message says why and what to do."""

    def __init__(self, message: str, status: int = 422):
        super().__init__(message)
        self.status = status


@dataclass(frozen=True)
class StoredFile:
    name: str
    size: int
    sha256: str


def safe_name(name: str) -> str:
    """The file's own name (no folders), with characters outside [A-Za-z0-9._-] replaced."""
    base = PurePosixPath(name.replace("\\", "/")).name
    cleaned = _SAFE_NAME.sub("_", base).lstrip(".")
    if not cleaned:
        raise UploadRefused(f"file name {name!r} has no usable characters; rename the photo")
    return cleaned


def spool(stream: BinaryIO, limit: int, what: str) -> tuple[Path, int, str]:
    """Copy `stream` to a temporary file, refusing it past `limit` bytes: (path, size, sha256).
    The caller deletes the file."""
    digest, size = hashlib.sha256(), 0
    handle = tempfile.NamedTemporaryFile(prefix="kiln-upload-", delete=False)
    path = Path(handle.name)
    try:
        with handle:
            while chunk := stream.read(CHUNK):
                size += len(chunk)
                if size > limit:
                    raise UploadRefused(
                        f"{what} is larger than the limit of {limit:,} bytes; "
                        "downscale the photos or split the upload",
                        status=413,
                    )
                digest.update(chunk)
                handle.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return path, size, digest.hexdigest()


def check_photo(path: Path, name: str) -> None:
    """Refuse a file PIL cannot decode (a truncated JPEG, a renamed PDF, ...)."""
    if name == TRANSFORMS:
        return
    try:
        with Image.open(path) as image:
            image.verify()
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as err:
        raise UploadRefused(
            f"{name} is not a photo Kiln can read ({err.__class__.__name__}); "
            "upload JPEG, PNG, TIFF or WebP images"
        ) from None


def store_photo(
    store: ArtifactStore, job_id: str, name: str, stream: BinaryIO, settings: Settings
) -> StoredFile:
    """Check and store one uploaded file as `upload/<safe name>`."""
    name = safe_name(name)
    path, size, sha256 = spool(stream, settings.max_file_bytes, name)
    try:
        check_photo(path, name)
        store.put_file(job_key(job_id, f"upload/{name}"), path)
    finally:
        path.unlink(missing_ok=True)
    return StoredFile(name, size, sha256)


def store_zip(
    store: ArtifactStore,
    job_id: str,
    stream: BinaryIO,
    settings: Settings,
) -> list[StoredFile]:
    """Check every entry of an uploaded zip, then store its photos (all or none)."""
    path, _, _ = spool(stream, settings.max_upload_bytes, "the zip")
    try:
        return store_zip_file(store, job_id, path, settings)
    finally:
        path.unlink(missing_ok=True)


def store_zip_file(
    store: ArtifactStore, job_id: str, path: Path, settings: Settings
) -> list[StoredFile]:
    """`store_zip` of a zip already in a local file."""
    stored: list[StoredFile] = []
    try:
        with zipfile.ZipFile(path) as archive:
            entries = list(_checked_entries(archive, settings))
            names = _unique_names([entry.filename for entry in entries])
            for entry, name in zip(entries, names, strict=True):
                with archive.open(entry) as member:
                    stored.append(store_photo(store, job_id, name, member, settings))
    except zipfile.BadZipFile:
        raise UploadRefused("the upload is not a valid zip archive; re-create it") from None
    except BaseException:
        for done in stored:  # all or nothing
            store.delete(job_key(job_id, f"upload/{done.name}"))
        raise
    return stored


def job_limit_refusal(
    previous: dict[str, int], added: dict[str, int], settings: Settings
) -> str | None:
    """Why the job's files (name -> bytes) would pass a job limit with `added`, or None."""
    after = previous | added
    if len(after) > settings.max_images:
        return f"a job takes at most {settings.max_images} photos"
    if sum(after.values()) > settings.max_upload_bytes:
        return f"the job's upload would pass {settings.max_upload_bytes:,} bytes"
    return None


def _checked_entries(archive: zipfile.ZipFile, settings: Settings) -> Iterator[zipfile.ZipInfo]:
    infos = archive.infolist()
    files = [i for i in infos if not i.is_dir() and not _ignorable(i.filename)]
    if len(files) > settings.max_images:
        raise UploadRefused(
            f"the zip holds {len(files)} files, more than the limit of {settings.max_images}",
            status=413,
        )
    for info in infos:
        name = info.filename
        parts = PurePosixPath(name.replace("\\", "/")).parts
        if name.startswith(("/", "\\")) or (parts and parts[0].endswith(":")) or ".." in parts:
            raise UploadRefused(f"the zip entry {name!r} has an unsafe path; refused")
        if stat.S_ISLNK(info.external_attr >> 16):
            raise UploadRefused(f"the zip entry {name!r} is a symbolic link; refused")
        if info.file_size > settings.max_file_bytes:
            raise UploadRefused(
                f"the zip entry {name!r} expands to {info.file_size:,} bytes, more than the "
                f"limit of {settings.max_file_bytes:,}",
                status=413,
            )
        if info.file_size > CHUNK and info.file_size > settings.max_zip_ratio * max(
            info.compress_size, 1
        ):
            raise UploadRefused(
                f"the zip entry {name!r} expands {info.file_size / max(info.compress_size, 1):.0f}"
                " times: refused as a possible zip bomb",
                status=413,
            )
    yield from files


def _ignorable(name: str) -> bool:
    """Archive litter: macOS resource forks and Finder files."""
    parts = PurePosixPath(name).parts
    return "__MACOSX" in parts or PurePosixPath(name).name in (".DS_Store", "Thumbs.db")


def _unique_names(names: list[str]) -> list[str]:
    """Safe names, the second and later of one name suffixed -2, -3, ..."""
    out, seen = [], set()
    for raw in names:
        base = safe_name(raw)
        stem, suffix = Path(base).stem, Path(base).suffix
        name, k = base, 1
        while name in seen:
            k += 1
            name = f"{stem}-{k}{suffix}"
        seen.add(name)
        out.append(name)
    return out

"""The artifact store: one interface over a local directory and S3.

Terms used throughout:
- A *key* names one object. It is a POSIX-style relative path such as
  `jobs/<job_id>/poses/poses.json`: segments joined by `/`, none empty, `.` or `..`, and no
  backslash or NUL. Keys are checked once, here, before any backend sees them.
- A *prefix* selects keys by plain string prefix, as S3 does: `jobs/a` matches `jobs/a/x` and
  `jobs/ab/x`; end it with `/` to mean one folder. The empty prefix matches every key.
- Sizes are in bytes; times are timezone-aware UTC datetimes.

`open_store(url)` picks the backend from a URL: `file:///abs/path` (or a plain path) for
`DirectoryStore`, `s3://bucket/prefix` for `S3Store`.
"""

from __future__ import annotations

import inspect
import io
import json
import os
import urllib.parse
from abc import ABC, abstractmethod
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from pipeline.errors import ConfigError, InputError

DEFAULT_CHUNK_SIZE = 1 << 20
"""Bytes per chunk when streaming objects in or out (1 MiB)."""

SUPPORTED_SCHEMES = ("file", "s3")

_SEVEN_DAYS_S = 7 * 24 * 3600


@dataclass(frozen=True)
class ObjectInfo:
    """One stored object: its key, its size in bytes, and when it was last written (UTC)."""

    key: str
    size: int
    modified: datetime


def check_key(key: str) -> str:
    """Return `key` unchanged if it is a valid key, else raise `InputError` saying why."""
    if not isinstance(key, str) or not key:
        raise InputError(f"artifact key must be a non-empty string, got {key!r}")
    _check_characters(key, "key")
    for segment in key.split("/"):
        _check_segment(key, segment, "key")
    return key


def check_prefix(prefix: str) -> str:
    """Return `prefix` unchanged if it is a valid prefix ("" or a key, optionally ending in /)."""
    if not isinstance(prefix, str):
        raise InputError(f"artifact prefix must be a string, got {prefix!r}")
    if not prefix:
        return prefix
    _check_characters(prefix, "prefix")
    segments = prefix.split("/")
    if segments[-1] == "":
        segments.pop()  # One trailing slash means "this folder"; it is not an empty segment.
    for segment in segments:
        _check_segment(prefix, segment, "prefix")
    return prefix


def _check_characters(text: str, what: str) -> None:
    """Refuse characters that mean something else on some filesystem or URL."""
    if "\x00" in text:
        raise InputError(f"artifact {what} {text!r} contains a NUL character; remove it")
    if "\\" in text:
        raise InputError(f"artifact {what} {text!r} contains a backslash; use '/' between parts")
    if text.startswith("/"):
        raise InputError(f"artifact {what} {text!r} is absolute; drop the leading '/'")


def _check_segment(text: str, segment: str, what: str) -> None:
    """Refuse segments that would escape the store or alias another key."""
    if segment == "":
        raise InputError(
            f"artifact {what} {text!r} has an empty segment ('//' or a trailing '/'); remove it"
        )
    if segment in (".", ".."):
        raise InputError(
            f"artifact {what} {text!r} has a {segment!r} segment; name the object directly"
        )


class ArtifactStore(ABC):
    """Objects by key, in some backend; see the module docstring for keys and prefixes.

    Public methods check their arguments and then call the backend's `_`-prefixed method, so
    backends only ever see valid keys. Writes replace the whole object or leave the old one:
    a reader never sees a half-written object.
    """

    @property
    @abstractmethod
    def url(self) -> str:
        """The URL that `open_store` turns back into an equivalent store."""

    def put_bytes(self, key: str, data: bytes) -> None:
        """Store `data` under `key`, replacing any existing object."""
        self._put_bytes(check_key(key), bytes(data))

    def put_file(self, key: str, path: str | os.PathLike[str]) -> None:
        """Store the contents of the local file `path` under `key`."""
        self._put_file(check_key(key), Path(path))

    def put_stream(self, key: str, fileobj: BinaryIO, *, size_hint: int | None = None) -> int:
        """Store everything read from the binary file-like `fileobj` (from its current position).

        Reads in bounded chunks, so memory use does not grow with the object's size.
        `size_hint` is the expected size in bytes, if known; a backend may use it to size parts.
        Returns the number of bytes written.
        """
        if size_hint is not None and size_hint < 0:
            raise InputError(f"size_hint must be >= 0 bytes, got {size_hint}")
        return self._put_stream(check_key(key), fileobj, size_hint)

    def put_json(self, key: str, obj: Any) -> None:
        """Store `obj` as UTF-8 JSON with sorted keys, so equal objects give equal bytes.

        NaN and infinities are refused (ValueError): browsers' JSON.parse cannot read them.
        """
        text = json.dumps(obj, indent=2, sort_keys=True, allow_nan=False, ensure_ascii=False)
        self.put_bytes(key, (text + "\n").encode("utf-8"))

    def put_arrays(self, key: str, **arrays: Any) -> None:
        """Store named numpy arrays as one uncompressed `.npz`."""
        buffer = io.BytesIO()
        np.savez(buffer, **{name: np.asarray(value) for name, value in arrays.items()})
        self.put_bytes(key, buffer.getvalue())

    def get_bytes(self, key: str) -> bytes:
        """Return the whole object at `key`; raises `ArtifactNotFound` if there is none."""
        return self._get_bytes(check_key(key))

    def get_file(self, key: str, path: str | os.PathLike[str]) -> None:
        """Write the object at `key` to the local file `path`, creating its parent folders.

        Raises `ArtifactNotFound` (and leaves `path` alone) if there is no such object.
        """
        check_key(key)
        target = Path(path)
        target.parent.mkdir(parents=True, exist_ok=True)
        self._get_file(key, target)

    def get_json(self, key: str) -> Any:
        """Return the JSON object stored at `key` (see `put_json`)."""
        return json.loads(self.get_bytes(key))

    def get_arrays(self, key: str) -> dict[str, np.ndarray]:
        """The arrays stored at `key` by `put_arrays`, by name."""
        with np.load(io.BytesIO(self.get_bytes(key))) as data:
            return {name: data[name] for name in data.files}

    def open_stream(self, key: str, chunk_size: int = DEFAULT_CHUNK_SIZE) -> Iterator[bytes]:
        """Return an iterator over the object at `key` in chunks of at most `chunk_size` bytes.

        A missing key raises `ArtifactNotFound` here, not on the first `next()`. Exhaust or
        `close()` the iterator to release the underlying file or connection.
        """
        if chunk_size <= 0:
            raise InputError(f"chunk_size must be > 0 bytes, got {chunk_size}")
        return self._open_stream(check_key(key), chunk_size)

    def list(self, prefix: str = "") -> list[ObjectInfo]:
        """Every object whose key starts with `prefix`, at any depth, sorted by key."""
        return sorted(self._list(check_prefix(prefix)), key=lambda info: info.key)

    def exists(self, key: str) -> bool:
        """Whether an object is stored at `key`."""
        return self._exists(check_key(key))

    def delete(self, key: str) -> None:
        """Delete the object at `key`; deleting a missing object is not an error."""
        self._delete(check_key(key))

    def delete_prefix(self, prefix: str) -> int:
        """Delete every object whose key starts with `prefix`; return how many were deleted.

        The empty prefix is refused: a bug that computes "" must not wipe the whole store.
        """
        if not prefix:
            raise InputError("delete_prefix needs a non-empty prefix such as 'jobs/<job_id>/'")
        return self._delete_prefix(check_prefix(prefix))

    def presigned_url(self, key: str, expires_s: int = 3600) -> str | None:
        """A URL that lets anyone GET the object for `expires_s` seconds (at most 7 days).

        None where the backend has no such URLs (a local directory). The object's existence
        is not checked.
        """
        if not 0 < expires_s <= _SEVEN_DAYS_S:
            raise InputError(f"expires_s must be in 1..{_SEVEN_DAYS_S} seconds, got {expires_s}")
        return self._presigned_url(check_key(key), expires_s)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.url!r})"

    # Backend hooks: arguments are already checked. The defaults route everything through
    # streams; backends override them where they have something faster.

    def _put_bytes(self, key: str, data: bytes) -> None:
        self._put_stream(key, io.BytesIO(data), len(data))

    def _put_file(self, key: str, path: Path) -> None:
        with path.open("rb") as fileobj:
            self._put_stream(key, fileobj, os.fstat(fileobj.fileno()).st_size)

    def _get_bytes(self, key: str) -> bytes:
        return b"".join(self._open_stream(key, DEFAULT_CHUNK_SIZE))

    def _presigned_url(self, key: str, expires_s: int) -> str | None:
        return None

    @abstractmethod
    def _put_stream(self, key: str, fileobj: BinaryIO, size_hint: int | None) -> int: ...

    @abstractmethod
    def _get_file(self, key: str, path: Path) -> None: ...

    @abstractmethod
    def _open_stream(self, key: str, chunk_size: int) -> Iterator[bytes]:
        """Open eagerly (raising `ArtifactNotFound` now) and return a lazy chunk iterator."""

    @abstractmethod
    def _list(self, prefix: str) -> Iterable[ObjectInfo]: ...

    @abstractmethod
    def _exists(self, key: str) -> bool: ...

    @abstractmethod
    def _delete(self, key: str) -> None: ...

    @abstractmethod
    def _delete_prefix(self, prefix: str) -> int: ...


def open_store(url: str, **options: Any) -> ArtifactStore:
    """Open the store that `url` names.

    - `file:///abs/path` or a plain path (relative paths are resolved now): `DirectoryStore`.
    - `s3://bucket` or `s3://bucket/prefix`: `S3Store`; `options` go to it (`endpoint_url`,
      `region`, `create_bucket`, `multipart_threshold`, ...). Without `endpoint_url`,
      `KILN_S3_ENDPOINT_URL` is used if set; credentials come from boto3's usual environment.

    Raises `ConfigError` (an `InputError`) for an unsupported scheme or malformed URL.
    """
    if not isinstance(url, str) or not url.strip():
        raise ConfigError(f"artifact store URL must be a non-empty string, got {url!r}")
    if "://" not in url:
        return _open_directory(Path(url).resolve(), options)
    parts = urllib.parse.urlsplit(url)
    if parts.scheme == "file":
        return _open_directory(_file_url_path(url, parts), options)
    if parts.scheme == "s3":
        return _open_s3(url, parts, options)
    raise ConfigError(
        f"artifact store URL {url!r} has unsupported scheme {parts.scheme!r}; "
        f"use one of {', '.join(s + '://' for s in SUPPORTED_SCHEMES)} or a plain path"
    )


def _file_url_path(url: str, parts: urllib.parse.SplitResult) -> Path:
    """The local path of a `file://` URL; only local hosts make sense for a directory."""
    if parts.netloc not in ("", "localhost"):
        raise ConfigError(f"file URL {url!r} names host {parts.netloc!r}; use file:///abs/path")
    if parts.query or parts.fragment:
        raise ConfigError(f"file URL {url!r} must not have a query or fragment")
    path = Path(urllib.parse.unquote(parts.path))
    if not path.is_absolute() or not parts.path:
        raise ConfigError(f"file URL {url!r} must hold an absolute path: file:///abs/path")
    return path


def _open_directory(root: Path, options: dict[str, Any]) -> ArtifactStore:
    from workers.directory_store import DirectoryStore  # Imported here: it imports this module.

    if options:
        raise ConfigError(
            f"a directory artifact store takes no options, got {', '.join(sorted(options))}"
        )
    return DirectoryStore(root)


def _open_s3(url: str, parts: urllib.parse.SplitResult, options: dict[str, Any]) -> ArtifactStore:
    from workers.s3_store import S3Store  # Imported here so directory users need no boto3.

    if not parts.netloc:
        raise ConfigError(f"S3 URL {url!r} names no bucket; use s3://bucket/prefix")
    if parts.query or parts.fragment:
        raise ConfigError(f"S3 URL {url!r} must not have a query or fragment")
    known = set(inspect.signature(S3Store).parameters) - {"bucket", "prefix"}
    unknown = sorted(set(options) - known)
    if unknown:
        raise ConfigError(
            f"unknown S3 artifact store option(s) {', '.join(unknown)}; "
            f"known: {', '.join(sorted(known))}"
        )
    options = dict(options)
    if options.get("endpoint_url") is None:
        options["endpoint_url"] = os.environ.get("KILN_S3_ENDPOINT_URL") or None
    return S3Store(parts.netloc, urllib.parse.unquote(parts.path).strip("/"), **options)

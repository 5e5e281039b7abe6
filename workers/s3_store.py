"""`S3Store`: artifacts as objects in an S3 bucket (AWS, MinIO, any S3 API) through boto3.

Key `k` is the object `<prefix>/k` in the bucket (just `k` without a prefix). Objects of at
least `multipart_threshold` bytes go up as multipart uploads in `multipart_chunksize` parts;
a streamed upload holds at most about `max_concurrency` parts in memory. Connection, timeout,
throttling and 5xx failures (after botocore's own retries) become `TransientError`, with the
boto error chained; a missing object becomes `ArtifactNotFound`. Other boto errors (e.g.
AccessDenied) are left as raised: they are configuration problems, not the user's input.
"""

from __future__ import annotations

import itertools
import urllib.parse
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, BinaryIO

import boto3
from boto3.exceptions import Boto3Error, RetriesExceededError, S3UploadFailedError
from boto3.s3.transfer import TransferConfig
from botocore.config import Config
from botocore.exceptions import (
    BotoCoreError,
    ClientError,
    ConnectionClosedError,
    ConnectTimeoutError,
    EndpointConnectionError,
    IncompleteReadError,
    ReadTimeoutError,
    ResponseStreamingError,
)

from pipeline.errors import ArtifactNotFound, ConfigError, InputError, KilnError, TransientError
from workers.artifact_store import ArtifactStore, ObjectInfo, check_key

MIB = 1 << 20
DEFAULT_MULTIPART_THRESHOLD = 16 * MIB
MIN_PART_SIZE = 5 * MIB
"""S3 refuses smaller parts (except the last one)."""
MAX_PARTS = 10_000
"""S3's limit on parts per multipart upload."""
DELETE_BATCH = 1000
"""S3's limit on keys per DeleteObjects request."""

_TRANSIENT_BOTO_ERRORS = (
    EndpointConnectionError,
    ConnectTimeoutError,
    ConnectionClosedError,
    ReadTimeoutError,
    ResponseStreamingError,
    IncompleteReadError,
)
_TRANSIENT_CODES = frozenset(
    {
        "SlowDown",
        "Throttling",
        "ThrottlingException",
        "RequestLimitExceeded",
        "TooManyRequests",
        "RequestTimeout",
        "InternalError",
        "ServiceUnavailable",
    }
)
_NOT_FOUND_CODES = frozenset({"NoSuchKey", "NotFound", "404"})


class S3Store(ArtifactStore):
    """An artifact store in S3 `bucket` under key prefix `prefix` ("" for the whole bucket).

    `client` is a ready boto3 S3 client; without one, a client is made from `endpoint_url`
    (e.g. `http://127.0.0.1:9000` for MinIO; path-style addressing is then used), `region`,
    the timeouts in seconds and `max_attempts` (botocore's standard retries, first try
    included), with credentials from boto3's usual environment variables and files.
    `create_bucket=True` creates the bucket if it does not exist yet.
    """

    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        client: Any = None,
        endpoint_url: str | None = None,
        region: str | None = None,
        *,
        create_bucket: bool = False,
        multipart_threshold: int = DEFAULT_MULTIPART_THRESHOLD,
        multipart_chunksize: int | None = None,
        max_concurrency: int = 8,
        connect_timeout_s: float = 10.0,
        read_timeout_s: float = 60.0,
        max_attempts: int = 5,
    ):
        if not bucket:
            raise ConfigError("S3 artifact store needs a bucket name")
        if client is not None and (endpoint_url or region):
            raise ConfigError("pass either an S3 client or endpoint_url/region, not both")
        self._bucket = bucket
        self._prefix = check_key(prefix) if prefix else ""
        self._threshold = multipart_threshold
        self._chunksize = multipart_chunksize or max(multipart_threshold, MIN_PART_SIZE)
        if self._chunksize < MIN_PART_SIZE:
            raise ConfigError(
                f"multipart_chunksize must be at least {MIN_PART_SIZE} bytes (S3's minimum part "
                f"size), got {self._chunksize}"
            )
        self._max_concurrency = max_concurrency
        self._client = client or _make_client(
            endpoint_url, region, connect_timeout_s, read_timeout_s, max_attempts
        )
        if create_bucket:
            self.ensure_bucket()

    @property
    def url(self) -> str:
        path = urllib.parse.quote(self._prefix)
        return f"s3://{self._bucket}/{path}" if path else f"s3://{self._bucket}"

    @property
    def bucket(self) -> str:
        """The bucket's name."""
        return self._bucket

    @property
    def prefix(self) -> str:
        """The key prefix inside the bucket, without a trailing slash ("" for none)."""
        return self._prefix

    @property
    def client(self) -> Any:
        """The boto3 S3 client, for what this interface does not cover."""
        return self._client

    def ensure_bucket(self) -> None:
        """Create the bucket if it does not exist (in the client's region)."""
        with self._errors():
            if self._bucket_exists():
                return
            location = self._client.meta.region_name
            extra: dict[str, Any] = {}
            if location and location != "us-east-1":  # us-east-1 refuses its own name here.
                extra["CreateBucketConfiguration"] = {"LocationConstraint": location}
            try:
                self._client.create_bucket(Bucket=self._bucket, **extra)
            except ClientError as err:
                if _error_code(err) != "BucketAlreadyOwnedByYou":  # Lost a creation race.
                    raise

    def _bucket_exists(self) -> bool:
        try:
            self._client.head_bucket(Bucket=self._bucket)
        except ClientError as err:
            if _status(err) == 404:
                return False
            raise
        return True

    def _object_key(self, key: str) -> str:
        return f"{self._prefix}/{key}" if self._prefix else key

    def _object_prefix(self, prefix: str) -> str:
        return f"{self._prefix}/{prefix}" if self._prefix else prefix

    def _transfer_config(self, size_hint: int | None) -> TransferConfig:
        """Transfer settings; parts grow past `multipart_chunksize` only to stay in MAX_PARTS."""
        chunksize = self._chunksize
        if size_hint:
            chunksize = max(chunksize, -(-size_hint // MAX_PARTS))
        config = TransferConfig(
            multipart_threshold=self._threshold,
            multipart_chunksize=chunksize,
            max_concurrency=self._max_concurrency,
            # The CRT client ignores the settings above, and with them the memory bound.
            preferred_transfer_client="classic",
        )
        config.max_in_memory_upload_chunks = self._max_concurrency
        return config

    def _put_bytes(self, key: str, data: bytes) -> None:
        if len(data) >= self._threshold:
            super()._put_bytes(key, data)
            return
        with self._errors(key):
            self._client.put_object(
                Bucket=self._bucket, Key=self._object_key(key), Body=data, **_content_type(key)
            )

    def _put_file(self, key: str, path: Path) -> None:
        config = self._transfer_config(path.stat().st_size)
        extra = {"ContentType": _content_type(key)["ContentType"]}
        with self._errors(key):
            self._client.upload_file(
                str(path), self._bucket, self._object_key(key), Config=config, ExtraArgs=extra
            )

    def _put_stream(self, key: str, fileobj: BinaryIO, size_hint: int | None) -> int:
        reader = _CountingReader(fileobj)
        config = self._transfer_config(size_hint)
        extra = {"ContentType": _content_type(key)["ContentType"]}
        with self._errors(key):
            self._client.upload_fileobj(
                reader, self._bucket, self._object_key(key), Config=config, ExtraArgs=extra
            )
        return reader.count

    def _get_bytes(self, key: str) -> bytes:
        with self._errors(key):
            response = self._client.get_object(Bucket=self._bucket, Key=self._object_key(key))
            with response["Body"] as body:
                return body.read()

    def _get_file(self, key: str, path: Path) -> None:
        config = self._transfer_config(None)
        with self._errors(key):
            # s3transfer writes to a temporary name and renames it, so `path` is never partial.
            self._client.download_file(
                self._bucket, self._object_key(key), str(path), Config=config
            )

    def _open_stream(self, key: str, chunk_size: int) -> Iterator[bytes]:
        with self._errors(key):
            response = self._client.get_object(Bucket=self._bucket, Key=self._object_key(key))
        return self._body_chunks(key, response["Body"], chunk_size)

    def _body_chunks(self, key: str, body: Any, chunk_size: int) -> Iterator[bytes]:
        with body, self._errors(key):
            yield from body.iter_chunks(chunk_size)

    def _list(self, prefix: str) -> Iterable[ObjectInfo]:
        strip = len(self._prefix) + 1 if self._prefix else 0
        for item in self._list_raw(self._object_prefix(prefix)):
            key = item["Key"][strip:]
            # Skip what this interface could not address: e.g. the zero-byte "folder/"
            # markers that S3 consoles create.
            if _is_valid_key(key):
                yield ObjectInfo(key, item["Size"], item["LastModified"])

    def _list_raw(self, object_prefix: str) -> Iterator[dict[str, Any]]:
        paginator = self._client.get_paginator("list_objects_v2")
        with self._errors():
            for page in paginator.paginate(Bucket=self._bucket, Prefix=object_prefix):
                yield from page.get("Contents", [])

    def _exists(self, key: str) -> bool:
        try:
            with self._errors(key):
                self._client.head_object(Bucket=self._bucket, Key=self._object_key(key))
        except ArtifactNotFound:
            return False
        return True

    def _delete(self, key: str) -> None:
        with self._errors(key):
            self._client.delete_object(Bucket=self._bucket, Key=self._object_key(key))

    def _delete_prefix(self, prefix: str) -> int:
        keys = (item["Key"] for item in self._list_raw(self._object_prefix(prefix)))
        deleted = 0
        while batch := list(itertools.islice(keys, DELETE_BATCH)):
            self._delete_batch(batch)
            deleted += len(batch)
        return deleted

    def _delete_batch(self, object_keys: list[str]) -> None:
        request = {"Objects": [{"Key": key} for key in object_keys], "Quiet": True}
        with self._errors():
            response = self._client.delete_objects(Bucket=self._bucket, Delete=request)
        failures = response.get("Errors", [])
        if not failures:
            return
        first = failures[0]
        message = (
            f"could not delete {len(failures)} of {len(object_keys)} objects in "
            f"s3://{self._bucket}, e.g. {first.get('Key')!r}: {first.get('Code')} "
            f"{first.get('Message', '')}"
        )
        if all(failure.get("Code") in _TRANSIENT_CODES for failure in failures):
            raise TransientError(message)
        raise KilnError(message)

    def _presigned_url(self, key: str, expires_s: int) -> str | None:
        return self._client.generate_presigned_url(
            "get_object",
            Params={"Bucket": self._bucket, "Key": self._object_key(key)},
            ExpiresIn=expires_s,
        )

    @contextmanager
    def _errors(self, key: str | None = None) -> Iterator[None]:
        """Turn boto errors into Kiln's (see the module docstring); `key` names a missing one."""
        try:
            yield
        except (BotoCoreError, ClientError, Boto3Error) as err:
            translated = self._translate(err, key)
            if translated is None:
                raise
            raise translated from err

    def _translate(self, err: BaseException, key: str | None) -> KilnError | None:
        if isinstance(err, S3UploadFailedError) and err.__context__ is not None:
            return self._translate(err.__context__, key)  # boto3 wraps the ClientError.
        if isinstance(err, (RetriesExceededError, *_TRANSIENT_BOTO_ERRORS)):
            return TransientError(
                f"S3 at {self._endpoint()} is unreachable or too slow ({err}); try again later"
            )
        if not isinstance(err, ClientError):
            return None
        code = _error_code(err)
        if key is not None and (code in _NOT_FOUND_CODES or _status(err) == 404):
            return ArtifactNotFound(key)
        if code in _TRANSIENT_CODES or _status(err) >= 500:
            return TransientError(
                f"S3 at {self._endpoint()} is overloaded or failing ({code}); try again later"
            )
        return None

    def _endpoint(self) -> str:
        return str(self._client.meta.endpoint_url)


class _CountingReader:
    """A read-only view of a binary file object that counts the bytes read through it.

    It has no `seek`, so boto3 treats it as a stream and reads it part by part.
    """

    def __init__(self, fileobj: BinaryIO):
        self._fileobj = fileobj
        self.count = 0

    def read(self, size: int = -1) -> bytes:
        data = self._fileobj.read(size)
        self.count += len(data)
        return data


def _make_client(
    endpoint_url: str | None,
    region: str | None,
    connect_timeout_s: float,
    read_timeout_s: float,
    max_attempts: int,
) -> Any:
    config = Config(
        signature_version="s3v4",
        connect_timeout=connect_timeout_s,
        read_timeout=read_timeout_s,
        retries={"mode": "standard", "max_attempts": max_attempts},
        # Self-hosted endpoints (MinIO, moto) rarely have a DNS name per bucket.
        s3={"addressing_style": "path"} if endpoint_url else None,
    )
    # A session of its own: boto3's default session is not safe to share across threads.
    session = boto3.session.Session()
    return session.client("s3", endpoint_url=endpoint_url, region_name=region, config=config)


def _is_valid_key(key: str) -> bool:
    try:
        check_key(key)
    except InputError:
        return False
    return True


def _error_code(err: ClientError) -> str:
    return str(err.response.get("Error", {}).get("Code", ""))


def _status(err: ClientError) -> int:
    return int(err.response.get("ResponseMetadata", {}).get("HTTPStatusCode", 0))


# What a browser opening a presigned link needs to see (the viewer bundle is HTML); a gzipped
# file is served as such, not with Content-Encoding, so a download keeps its bytes.
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".json": "application/json",
    ".glb": "model/gltf-binary",
    ".gz": "application/gzip",
    ".png": "image/png",
    ".jpg": "image/jpeg",
    ".jpeg": "image/jpeg",
    ".md": "text/markdown",
}


def _content_type(key: str) -> dict[str, str]:
    """{"ContentType": ...} for an object key, by its last extension."""
    name = key.rsplit("/", 1)[-1].lower()
    suffix = name[name.rfind(".") :] if "." in name else ""
    return {"ContentType": _CONTENT_TYPES.get(suffix, "application/octet-stream")}

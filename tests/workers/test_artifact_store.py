"""Tests for the artifact store: every property is checked on both backends.

The S3 backend runs against moto's server on 127.0.0.1 (started once for the module, on an
ephemeral port); no test sends traffic anywhere else.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import random
import socket
import urllib.parse
import urllib.request
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import boto3
import numpy as np
import pytest
from botocore.exceptions import ClientError, EndpointConnectionError
from botocore.stub import Stubber

from pipeline.errors import ArtifactNotFound, InputError, TransientError
from workers.artifact_store import ArtifactStore, ObjectInfo, open_store
from workers.directory_store import DirectoryStore
from workers.s3_store import MIN_PART_SIZE, S3Store

MIB = 1 << 20
SMALL_THRESHOLD = MIN_PART_SIZE
LARGE_SIZE = 40 * MIB
STORE_PREFIX = "kiln/test"

BAD_KEYS = [
    "",
    "/jobs/a",
    "jobs\\a",
    "jobs/../etc",
    "..",
    "jobs/./a",
    ".",
    "jobs//a",
    "jobs/a/",
    "jobs/\x00a",
]


pytestmark = pytest.mark.usefixtures("aws_env")


def _s3_store(endpoint: str, **options: object) -> S3Store:
    """A store in a bucket of its own, so tests sharing the moto server cannot interfere."""
    bucket = f"kiln-test-{uuid.uuid4().hex[:12]}"
    return S3Store(bucket, STORE_PREFIX, endpoint_url=endpoint, create_bucket=True, **options)


@pytest.fixture(params=["directory", "s3"])
def store(request: pytest.FixtureRequest, tmp_path: Path) -> ArtifactStore:
    if request.param == "directory":
        return DirectoryStore(tmp_path / "store")
    return _s3_store(request.getfixturevalue("moto_endpoint"), multipart_threshold=SMALL_THRESHOLD)


@pytest.fixture
def s3_store(moto_endpoint: str) -> S3Store:
    return _s3_store(moto_endpoint, multipart_threshold=SMALL_THRESHOLD)


class _PatternReader:
    """A binary stream of `size` seeded random bytes that records its reads' sizes and hash.

    `fail_after` bytes: raise `_ReaderFailed` once that many have been read, like a dropped
    upload.
    """

    def __init__(self, size: int, seed: int = 0, fail_after: int | None = None):
        self._left = size
        self._rng = random.Random(seed)
        self._fail_after = fail_after
        self.read_sizes: list[int] = []
        self.sha256 = hashlib.sha256()
        self.total = 0

    def read(self, size: int = -1) -> bytes:
        self.read_sizes.append(size)
        if self._fail_after is not None and self.total >= self._fail_after:
            raise _ReaderFailed(f"simulated failure after {self.total} bytes")
        n = self._left if size < 0 else min(size, self._left)
        data = self._rng.randbytes(n)
        self._left -= n
        self.total += n
        self.sha256.update(data)
        return data


class _ReaderFailed(Exception):
    pass


def _stream_sha256(chunks: Iterator[bytes]) -> tuple[str, int]:
    digest = hashlib.sha256()
    size = 0
    for chunk in chunks:
        digest.update(chunk)
        size += len(chunk)
    return digest.hexdigest(), size


def _closed_port() -> int:
    """A port on 127.0.0.1 that nothing listens on (bound once, then released)."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def test_bytes_round_trip_and_overwrite(store: ArtifactStore) -> None:
    store.put_bytes("jobs/j1/report/blob.bin", b"\x00first")
    assert store.get_bytes("jobs/j1/report/blob.bin") == b"\x00first"
    store.put_bytes("jobs/j1/report/blob.bin", b"second")
    assert store.get_bytes("jobs/j1/report/blob.bin") == b"second"
    store.put_bytes("jobs/j1/report/empty", b"")
    assert store.get_bytes("jobs/j1/report/empty") == b""


def test_file_round_trip_creates_parent_folders(store: ArtifactStore, tmp_path: Path) -> None:
    source = tmp_path / "in.bin"
    source.write_bytes(os.urandom(100_000))
    store.put_file("jobs/j1/input/in.bin", source)
    target = tmp_path / "out" / "deeper" / "in.bin"
    store.get_file("jobs/j1/input/in.bin", target)
    assert target.read_bytes() == source.read_bytes()


def test_stream_round_trip_in_bounded_chunks(store: ArtifactStore) -> None:
    data = os.urandom(300_000)
    assert store.put_stream("jobs/j1/field/ckpt", io.BytesIO(data), size_hint=len(data)) == 300_000
    chunks = list(store.open_stream("jobs/j1/field/ckpt", chunk_size=65_536))
    assert b"".join(chunks) == data
    assert max(len(chunk) for chunk in chunks) <= 65_536


def test_put_stream_reads_from_the_current_position(store: ArtifactStore) -> None:
    fileobj = io.BytesIO(b"headerPAYLOAD")
    fileobj.seek(6)
    assert store.put_stream("a/payload", fileobj) == 7
    assert store.get_bytes("a/payload") == b"PAYLOAD"


def test_json_round_trip_is_deterministic(store: ArtifactStore) -> None:
    manifest = {"stage": "poses", "checksums": {"poses.json": "ab12"}, "n": 3, "name": "Köln"}
    store.put_json("jobs/j1/poses/done.json", manifest)
    assert store.get_json("jobs/j1/poses/done.json") == manifest
    first = store.get_bytes("jobs/j1/poses/done.json")
    store.put_json("jobs/j1/poses/done.json", dict(reversed(list(manifest.items()))))
    assert store.get_bytes("jobs/j1/poses/done.json") == first
    assert json.loads(first) == manifest


def test_arrays_round_trip_with_names_dtypes_and_shapes(store: ArtifactStore) -> None:
    arrays = {
        "vertices": np.arange(12, dtype=np.float32).reshape(4, 3),
        "faces": np.array([[0, 1, 2], [0, 2, 3]], np.int32),
        "near": np.array([True, False]),
    }
    store.put_arrays("jobs/j1/mesh/mesh.npz", **arrays)
    back = store.get_arrays("jobs/j1/mesh/mesh.npz")
    assert set(back) == set(arrays)
    for name, value in arrays.items():
        assert back[name].dtype == value.dtype and np.array_equal(back[name], value)


def test_put_json_refuses_nan(store: ArtifactStore) -> None:
    with pytest.raises(ValueError):
        store.put_json("jobs/j1/report/metrics.json", {"psnr": float("nan")})
    assert not store.exists("jobs/j1/report/metrics.json")


def test_list_is_recursive_sorted_and_matches_string_prefixes(store: ArtifactStore) -> None:
    contents = {
        "jobs/a/poses/poses.json": b"123",
        "jobs/a/input/0001.jpg": b"12345",
        "jobs/ab/mesh/mesh.ply": b"1",
        "jobs/b/export/scene.glb.gz": b"12",
        "top.txt": b"",
    }
    before = datetime.now(UTC) - timedelta(minutes=5)
    for key, data in contents.items():
        store.put_bytes(key, data)

    everything = store.list()
    assert [info.key for info in everything] == sorted(contents)
    assert {info.key: info.size for info in everything} == {k: len(v) for k, v in contents.items()}
    assert all(isinstance(info, ObjectInfo) and info.modified > before for info in everything)

    assert [i.key for i in store.list("jobs/a/")] == [
        "jobs/a/input/0001.jpg",
        "jobs/a/poses/poses.json",
    ]
    assert [i.key for i in store.list("jobs/a")] == [
        "jobs/a/input/0001.jpg",
        "jobs/a/poses/poses.json",
        "jobs/ab/mesh/mesh.ply",
    ]
    assert [i.key for i in store.list("jobs/b/export/scene.glb.gz")] == [
        "jobs/b/export/scene.glb.gz"
    ]
    assert store.list("jobs/c/") == []
    assert store.list("missing/deeper/") == []


def test_exists_and_delete(store: ArtifactStore) -> None:
    store.put_bytes("jobs/j1/mesh/mesh.ply", b"ply")
    assert store.exists("jobs/j1/mesh/mesh.ply")
    assert not store.exists("jobs/j1/mesh")  # A folder of objects is not an object.
    store.delete("jobs/j1/mesh/mesh.ply")
    assert not store.exists("jobs/j1/mesh/mesh.ply")
    store.delete("jobs/j1/mesh/mesh.ply")  # Deleting again is fine.
    store.delete("never/written")


def test_delete_prefix_counts_and_spares_other_keys(store: ArtifactStore) -> None:
    for i in range(5):
        store.put_bytes(f"jobs/a/grid/block{i}", b"x")
    store.put_bytes("jobs/ab/keep", b"x")
    store.put_bytes("jobs/b/keep", b"x")

    assert store.delete_prefix("jobs/a/") == 5
    assert [info.key for info in store.list()] == ["jobs/ab/keep", "jobs/b/keep"]
    assert store.delete_prefix("jobs/a/") == 0
    assert store.delete_prefix("jobs/a") == 1  # A string prefix: it matches jobs/ab too.
    with pytest.raises(InputError, match="non-empty prefix"):
        store.delete_prefix("")
    assert [info.key for info in store.list()] == ["jobs/b/keep"]


def test_missing_key_raises_artifact_not_found(store: ArtifactStore, tmp_path: Path) -> None:
    for read in (
        store.get_bytes,
        store.get_json,
        lambda key: store.get_file(key, tmp_path / "out.bin"),
        store.open_stream,  # Raises on the call, not on the first next().
    ):
        with pytest.raises(ArtifactNotFound) as caught:
            read("jobs/none/poses/poses.json")
        assert caught.value.key == "jobs/none/poses/poses.json"
    assert not (tmp_path / "out.bin").exists()


@pytest.mark.parametrize("key", BAD_KEYS)
def test_bad_keys_raise_input_error(store: ArtifactStore, key: str) -> None:
    for call in (
        lambda: store.put_bytes(key, b"x"),
        lambda: store.put_stream(key, io.BytesIO(b"x")),
        lambda: store.get_bytes(key),
        lambda: store.open_stream(key),
        lambda: store.exists(key),
        lambda: store.delete(key),
        lambda: store.presigned_url(key),
    ):
        with pytest.raises(InputError, match="artifact key"):
            call()


@pytest.mark.parametrize("prefix", ["/jobs", "jobs//a", "jobs/../x", "a\\b", "./jobs"])
def test_bad_prefixes_raise_input_error(store: ArtifactStore, prefix: str) -> None:
    with pytest.raises(InputError, match="artifact prefix"):
        store.list(prefix)
    with pytest.raises(InputError, match="artifact prefix"):
        store.delete_prefix(prefix)


def test_large_stream_is_bounded_and_identical(store: ArtifactStore) -> None:
    reader = _PatternReader(LARGE_SIZE, seed=7)
    assert store.put_stream("jobs/j1/field/big.bin", reader) == LARGE_SIZE

    assert -1 not in reader.read_sizes, "put_stream must never read the whole stream at once"
    assert max(reader.read_sizes) <= SMALL_THRESHOLD
    digest, size = _stream_sha256(store.open_stream("jobs/j1/field/big.bin"))
    assert (digest, size) == (reader.sha256.hexdigest(), LARGE_SIZE)
    assert store.list("jobs/j1/field/")[0].size == LARGE_SIZE


def test_large_s3_stream_is_a_multipart_upload(s3_store: S3Store) -> None:
    s3_store.put_stream("big.bin", _PatternReader(LARGE_SIZE, seed=3))
    head = s3_store.client.head_object(Bucket=s3_store.bucket, Key=f"{STORE_PREFIX}/big.bin")
    # A multipart ETag is "<md5 of the part md5s>-<number of parts>".
    assert head["ETag"].strip('"').endswith(f"-{LARGE_SIZE // SMALL_THRESHOLD}")


def test_large_s3_file_round_trip(s3_store: S3Store, tmp_path: Path) -> None:
    source = tmp_path / "big.bin"
    source.write_bytes(random.Random(5).randbytes(12 * MIB))
    s3_store.put_file("big.bin", source)
    head = s3_store.client.head_object(Bucket=s3_store.bucket, Key=f"{STORE_PREFIX}/big.bin")
    assert "-" in head["ETag"]
    s3_store.get_file("big.bin", tmp_path / "back.bin")
    assert (tmp_path / "back.bin").read_bytes() == source.read_bytes()


def test_failed_stream_leaves_the_old_object(store: ArtifactStore) -> None:
    store.put_bytes("jobs/j1/field/ckpt", b"old")
    # Past the multipart threshold, so S3 has started a multipart upload when it fails.
    reader = _PatternReader(LARGE_SIZE, fail_after=SMALL_THRESHOLD + 2 * MIB)
    with pytest.raises(_ReaderFailed):
        store.put_stream("jobs/j1/field/ckpt", reader)
    with pytest.raises(_ReaderFailed):
        store.put_stream("jobs/j1/field/new", _PatternReader(LARGE_SIZE, fail_after=3 * MIB))

    assert store.get_bytes("jobs/j1/field/ckpt") == b"old"
    assert not store.exists("jobs/j1/field/new")
    assert [info.key for info in store.list()] == ["jobs/j1/field/ckpt"]
    if isinstance(store, S3Store):  # The started multipart upload was aborted, not left open.
        assert "Uploads" not in store.client.list_multipart_uploads(Bucket=store.bucket)


def test_failed_directory_write_leaves_no_temp_file(tmp_path: Path) -> None:
    store = DirectoryStore(tmp_path / "store")
    with pytest.raises(_ReaderFailed):
        store.put_stream("jobs/j1/field/ckpt", _PatternReader(4 * MIB, fail_after=2 * MIB))
    leftovers = [path for path in store.root.rglob("*") if path.is_file()]
    assert leftovers == []


def test_directory_listing_ignores_temp_files(tmp_path: Path) -> None:
    store = DirectoryStore(tmp_path / "store")
    store.put_bytes("jobs/a/x", b"x")
    # What a crash mid-write leaves behind.
    (store.root / "jobs" / "a" / ".\\kiln-tmp-0123456789abcdef").write_bytes(b"partial")
    assert [info.key for info in store.list()] == ["jobs/a/x"]
    assert store.delete_prefix("jobs/") == 1


def test_directory_delete_prefix_removes_empty_folders(tmp_path: Path) -> None:
    store = DirectoryStore(tmp_path / "store")
    store.put_bytes("jobs/a/grid/b0", b"x")
    store.put_bytes("jobs/b/grid/b0", b"x")
    store.delete_prefix("jobs/a/")
    assert not (store.root / "jobs" / "a").exists()
    assert (store.root / "jobs" / "b" / "grid" / "b0").is_file()


def test_directory_refuses_keys_that_clash_with_folders(tmp_path: Path) -> None:
    store = DirectoryStore(tmp_path / "store")
    store.put_bytes("a/b", b"object")
    with pytest.raises(InputError, match="folder path is an object"):
        store.put_bytes("a/b/c", b"x")
    store.put_bytes("x/y/z", b"object")
    with pytest.raises(InputError, match="folder of other objects"):
        store.put_bytes("x/y", b"x")
    assert [info.key for info in store.list()] == ["a/b", "x/y/z"]


def test_s3_presigned_url_downloads_with_plain_http(s3_store: S3Store) -> None:
    data = os.urandom(50_000)
    s3_store.put_bytes("jobs/j1/export/scene.glb.gz", data)
    url = s3_store.presigned_url("jobs/j1/export/scene.glb.gz", expires_s=60)
    assert url is not None
    assert urllib.parse.urlsplit(url).hostname == "127.0.0.1"
    direct = urllib.request.build_opener(urllib.request.ProxyHandler({}))
    with direct.open(url, timeout=10) as response:
        assert response.read() == data


def test_directory_has_no_presigned_url(tmp_path: Path) -> None:
    store = DirectoryStore(tmp_path / "store")
    store.put_bytes("a", b"x")
    assert store.presigned_url("a") is None


@pytest.mark.parametrize("expires_s", [0, -1, 8 * 24 * 3600])
def test_presigned_url_refuses_bad_expiry(store: ArtifactStore, expires_s: int) -> None:
    with pytest.raises(InputError, match="expires_s"):
        store.presigned_url("a", expires_s=expires_s)


def test_s3_listing_skips_folder_markers(s3_store: S3Store) -> None:
    s3_store.client.put_object(Bucket=s3_store.bucket, Key=f"{STORE_PREFIX}/jobs/", Body=b"")
    s3_store.put_bytes("jobs/a", b"x")
    assert [info.key for info in s3_store.list()] == ["jobs/a"]


def test_url_reopens_an_equivalent_store(
    store: ArtifactStore, moto_endpoint: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("KILN_S3_ENDPOINT_URL", moto_endpoint)
    store.put_bytes("jobs/j1/x", b"shared")
    reopened = open_store(store.url)
    assert type(reopened) is type(store)
    assert reopened.url == store.url
    assert reopened.get_bytes("jobs/j1/x") == b"shared"


def test_open_store_directory_urls(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    by_url = open_store((tmp_path / "a b").as_uri())
    assert isinstance(by_url, DirectoryStore) and by_url.root == tmp_path / "a b"
    assert by_url.url == (tmp_path / "a b").as_uri()
    assert isinstance(open_store(str(tmp_path / "plain")), DirectoryStore)
    monkeypatch.chdir(tmp_path)
    relative = open_store("artifacts")
    assert isinstance(relative, DirectoryStore)
    assert relative.root == tmp_path / "artifacts" and relative.root.is_dir()


def test_open_store_s3_urls(monkeypatch: pytest.MonkeyPatch) -> None:
    store = open_store("s3://kiln-bucket/deploy/one/", region="eu-west-1")
    assert isinstance(store, S3Store)
    assert (store.bucket, store.prefix, store.url) == (
        "kiln-bucket",
        "deploy/one",
        "s3://kiln-bucket/deploy/one",
    )
    assert store.client.meta.region_name == "eu-west-1"
    assert open_store("s3://kiln-bucket").prefix == ""

    monkeypatch.setenv("KILN_S3_ENDPOINT_URL", "http://127.0.0.1:9000")
    assert open_store("s3://b").client.meta.endpoint_url == "http://127.0.0.1:9000"
    explicit = open_store("s3://b", endpoint_url="http://127.0.0.1:9001")
    assert explicit.client.meta.endpoint_url == "http://127.0.0.1:9001"


@pytest.mark.parametrize(
    ("url", "options", "message"),
    [
        ("gs://bucket/x", {}, "use one of file://, s3://"),
        ("", {}, "non-empty"),
        ("s3://", {}, "names no bucket"),
        ("s3:///prefix", {}, "names no bucket"),
        ("s3://b/a//c", {}, "empty segment"),
        ("s3://b/a", {"colour": "red"}, "unknown S3 artifact store option"),
        ("file://server/share", {}, "names host"),
        ("file:///tmp/x", {"endpoint_url": "http://127.0.0.1:1"}, "takes no options"),
    ],
)
def test_open_store_refuses_bad_urls(url: str, options: dict, message: str) -> None:
    with pytest.raises(InputError, match=message):
        open_store(url, **options)


def test_unreachable_s3_is_transient() -> None:
    store = open_store(
        "s3://kiln-bucket/p",
        endpoint_url=f"http://127.0.0.1:{_closed_port()}",
        connect_timeout_s=0.5,
        max_attempts=1,
    )
    for call in (
        lambda: store.put_bytes("a", b"x"),
        lambda: store.put_stream("a", io.BytesIO(b"x")),
        lambda: store.get_bytes("a"),
        lambda: store.open_stream("a"),
        lambda: store.exists("a"),
        lambda: store.list(),
        lambda: store.delete_prefix("a/"),
    ):
        with pytest.raises(TransientError, match="unreachable") as caught:
            call()
        assert isinstance(caught.value.__cause__, EndpointConnectionError)


def _stubbed_store() -> tuple[S3Store, Stubber]:
    # The endpoint is never contacted: the stubber answers every call.
    client = boto3.session.Session().client(
        "s3", endpoint_url="http://127.0.0.1:1", region_name="us-east-1"
    )
    return S3Store("kiln-bucket", client=client), Stubber(client)


@pytest.mark.parametrize(("code", "status"), [("SlowDown", 503), ("InternalError", 500)])
def test_s3_throttling_and_server_errors_are_transient(code: str, status: int) -> None:
    store, stubber = _stubbed_store()
    stubber.add_client_error("get_object", service_error_code=code, http_status_code=status)
    with stubber, pytest.raises(TransientError, match=code) as caught:
        store.get_bytes("a")
    assert isinstance(caught.value.__cause__, ClientError)


def test_s3_other_client_errors_pass_through() -> None:
    store, stubber = _stubbed_store()
    stubber.add_client_error("get_object", service_error_code="AccessDenied", http_status_code=403)
    stubber.add_client_error("head_object", service_error_code="404", http_status_code=404)
    with stubber:
        with pytest.raises(ClientError, match="AccessDenied"):
            store.get_bytes("a")
        assert not store.exists("a")


@pytest.mark.parametrize("through", ["bytes", "file", "stream"])
def test_s3_objects_carry_the_content_type_a_browser_needs(
    s3_store: S3Store, tmp_path: Path, through: str
) -> None:
    """A presigned link to the viewer bundle must open as a page, not download."""
    page = b"<!doctype html><title>viewer</title>"
    for key, expected in (
        ("jobs/j/export/viewer/index.html", "text/html; charset=utf-8"),
        ("jobs/j/export/scene.glb.gz", "application/gzip"),
        ("jobs/j/report/timings.json", "application/json"),
        ("jobs/j/field/params.npz", "application/octet-stream"),
    ):
        if through == "bytes":
            s3_store.put_bytes(key, page)
        elif through == "file":
            path = tmp_path / "object"
            path.write_bytes(page)
            s3_store.put_file(key, path)
        else:
            s3_store.put_stream(key, io.BytesIO(page))
        head = s3_store.client.head_object(Bucket=s3_store.bucket, Key=s3_store._object_key(key))
        assert head["ContentType"] == expected, key

"""Chunked, resumable uploads (`/v1/jobs/{id}/uploads`) through FastAPI's TestClient on
SQLite and a directory store: resuming, repeated and missing chunks, and every refusal."""

import hashlib
import io

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from services.api.app import create_app
from services.chunked_uploads import MIN_CHUNK_BYTES
from tests.services.test_api import auth, keys, make_settings, new_job, zipped

CHUNK = MIN_CHUNK_BYTES


@pytest.fixture
def api(tmp_path):
    settings = make_settings(tmp_path)
    a, b, admin = keys(settings)
    with TestClient(create_app(settings, dispatch=False)) as client:
        yield client, {"a": a, "b": b, "admin": admin}, settings


def photo(seed: int) -> bytes:
    """A PNG of noise (which does not compress), 3 chunks of CHUNK bytes."""
    pixels = np.random.default_rng(seed).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, "PNG")
    data = buffer.getvalue()
    assert 2 * CHUNK < len(data) < 4 * CHUNK
    return data


def open_upload(client, token, job_id, name, data, **extra):
    body = {"name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    return client.post(f"/v1/jobs/{job_id}/uploads", json={**body, **extra}, headers=auth(token))


def put_chunk(client, token, job_id, upload, index, data, **headers):
    piece = data[index * upload["chunk_size"] : (index + 1) * upload["chunk_size"]]
    return client.put(
        f"/v1/jobs/{job_id}/uploads/{upload['id']}/chunks/{index}",
        content=piece,
        headers={**auth(token), "Content-Type": "application/octet-stream", **headers},
    )


def send(client, token, job_id, name, data) -> dict:
    """Upload `data` whole in chunks, and complete it: the stored file."""
    upload = open_upload(client, token, job_id, name, data, chunk_size=CHUNK).json()
    for index in range(upload["chunks"]):
        assert put_chunk(client, token, job_id, upload, index, data).status_code == 200
    done = client.post(f"/v1/jobs/{job_id}/uploads/{upload['id']}/complete", headers=auth(token))
    assert done.status_code == 200, done.text
    return done.json()


def folder(settings, job_id, part) -> list[str]:
    path = settings.data_dir / "store" / "jobs" / job_id / part
    return sorted(p.name for p in path.rglob("*") if p.is_file()) if path.exists() else []


def test_chunks_in_any_order_repeated_and_missing_then_complete(api):
    client, tokens, settings = api
    token = tokens["a"]
    job = new_job(client, token)
    data = photo(1)
    response = open_upload(client, token, job["id"], "dir/p 1.png", data, chunk_size=CHUNK)
    assert response.status_code == 201
    upload = response.json()
    assert upload["name"] == "p_1.png" and upload["chunks"] == 3
    assert upload["missing"] == [0, 1, 2]
    for index in (2, 0, 2):  # out of order, one twice; chunk 1 "lost"
        assert put_chunk(client, token, job["id"], upload, index, data).status_code == 200
    status = client.get(f"/v1/jobs/{job['id']}/uploads/{upload['id']}", headers=auth(token))
    assert status.json()["missing"] == [1] and status.json()["received"] == [0, 2]
    assert status.json()["received_bytes"] == CHUNK + len(data) - 2 * CHUNK
    # a client that stopped opens the same file again and learns where to continue
    again = open_upload(client, token, job["id"], "dir/p 1.png", data)
    assert again.status_code == 200 and again.json()["id"] == upload["id"]
    assert again.json()["missing"] == [1]
    complete = f"/v1/jobs/{job['id']}/uploads/{upload['id']}/complete"
    early = client.post(complete, headers=auth(token))
    assert early.status_code == 409 and "chunks are missing (1)" in early.json()["detail"]
    sha = hashlib.sha256(data[CHUNK : 2 * CHUNK]).hexdigest()
    response = put_chunk(client, token, job["id"], upload, 1, data, **{"X-Chunk-SHA256": sha})
    assert response.status_code == 200 and response.json()["missing"] == []
    done = client.post(complete, headers=auth(token))
    assert done.status_code == 200
    assert done.json()["stored"] == [
        {"name": "p_1.png", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
    ]
    assert folder(settings, job["id"], "staging") == []
    stored = settings.data_dir / "store" / "jobs" / job["id"] / "upload" / "p_1.png"
    assert stored.read_bytes() == data
    assert client.get(f"/v1/jobs/{job['id']}/uploads", headers=auth(token)).json() == []
    send(client, token, job["id"], "q.png", photo(2))
    archive = zipped({"set/r.png": photo(3), "set/s.png": photo(4)})
    unpacked = send(client, token, job["id"], "more.zip", archive)
    assert [f["name"] for f in unpacked["stored"]] == ["r.png", "s.png"]
    assert unpacked["upload_files"] == 4
    committed = client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(token))
    assert committed.status_code == 200 and committed.json()["upload_files"] == 4
    late = put_chunk(client, token, job["id"], upload, 0, data)
    assert late.status_code == 409


@pytest.mark.parametrize(
    ("index", "cut", "headers", "status", "message"),
    [
        (0, slice(0, CHUNK + 1), {}, 413, "the request declares 16385"),
        (0, slice(0, CHUNK + 1), {"streamed": "1"}, 413, "more arrived"),
        (0, slice(0, CHUNK - 1), {}, 422, f"must be {CHUNK:,} bytes, got"),
        (3, slice(0, 10), {}, 422, "outside this upload"),
        (0, slice(0, CHUNK), {"X-Chunk-SHA256": "0" * 64}, 422, "damaged on the way"),
    ],
)
def test_a_refused_chunk_says_why_and_is_not_kept(api, index, cut, headers, status, message):
    client, tokens, settings = api
    token = tokens["a"]
    job = new_job(client, token)
    data = photo(4)
    upload = open_upload(client, token, job["id"], "p.png", data, chunk_size=CHUNK).json()
    # streamed: no Content-Length (chunked transfer encoding), so only the count stops it
    headers = dict(headers)
    content = iter([data[cut]]) if headers.pop("streamed", None) else data[cut]
    response = client.put(
        f"/v1/jobs/{job['id']}/uploads/{upload['id']}/chunks/{index}",
        content=content,
        headers={**auth(token), **headers},
    )
    assert response.status_code == status and message in response.json()["detail"]
    assert folder(settings, job["id"], "staging") == []
    status_now = client.get(f"/v1/jobs/{job['id']}/uploads/{upload['id']}", headers=auth(token))
    assert status_now.json()["received"] == []


@pytest.mark.parametrize(
    ("declared", "content", "status", "message"),
    [
        ("sha", b"this is text, not a photo" * 1000, 422, "not a photo"),
        ("other", None, 422, "sha256 is"),
    ],
)
def test_a_refused_file_deletes_its_upload_and_leaves_nothing(
    api, declared, content, status, message
):
    client, tokens, settings = api
    token = tokens["a"]
    job = new_job(client, token)
    data = content or photo(5)
    sha = hashlib.sha256(data if declared == "sha" else b"other").hexdigest()
    body = {"name": "p.png", "size": len(data), "sha256": sha, "chunk_size": CHUNK}
    upload = client.post(f"/v1/jobs/{job['id']}/uploads", json=body, headers=auth(token)).json()
    for index in range(upload["chunks"]):
        assert put_chunk(client, token, job["id"], upload, index, data).status_code == 200
    response = client.post(
        f"/v1/jobs/{job['id']}/uploads/{upload['id']}/complete", headers=auth(token)
    )
    assert response.status_code == status and message in response.json()["detail"]
    assert folder(settings, job["id"], "staging") == folder(settings, job["id"], "upload") == []
    gone = client.get(f"/v1/jobs/{job['id']}/uploads/{upload['id']}", headers=auth(token))
    assert gone.status_code == 404
    assert client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).json()["upload_files"] == 0


def test_opening_an_upload_checks_sizes_limits_and_ownership(api):
    client, tokens, settings = api
    token = tokens["a"]
    job = new_job(client, token)
    data = photo(6)
    too_big = {"name": "p.png", "size": settings.max_file_bytes + 1, "sha256": "a" * 64}
    response = client.post(f"/v1/jobs/{job['id']}/uploads", json=too_big, headers=auth(token))
    assert response.status_code == 413 and "larger than the limit" in response.json()["detail"]
    small = open_upload(client, token, job["id"], "p.png", data, chunk_size=1000)
    assert small.status_code == 422 and "chunk_size must be within" in small.json()["detail"]
    many = {"name": "p.png", "size": CHUNK * 10_001, "sha256": "a" * 64, "chunk_size": CHUNK}
    response = client.post(f"/v1/jobs/{job['id']}/uploads", json=many, headers=auth(token))
    assert response.status_code == 422 and "more than 10,000 chunks" in response.json()["detail"]
    bad = client.post(
        f"/v1/jobs/{job['id']}/uploads",
        json={"name": "p.png", "size": 10, "sha256": "not hex"},
        headers=auth(token),
    )
    assert bad.status_code == 422
    assert open_upload(client, tokens["b"], job["id"], "p.png", data).status_code == 404
    upload = open_upload(client, token, job["id"], "p.png", data, chunk_size=CHUNK).json()
    assert put_chunk(client, tokens["b"], job["id"], upload, 0, data).status_code == 404
    missing = client.get(f"/v1/jobs/{job['id']}/uploads/nope", headers=auth(token))
    assert missing.status_code == 404 and "no upload" in missing.json()["detail"]


def test_commit_waits_for_open_uploads_and_abandoning_one_deletes_its_chunks(api):
    client, tokens, settings = api
    token = tokens["a"]
    job = new_job(client, token)
    for seed in range(3):
        send(client, token, job["id"], f"p{seed}.png", photo(seed))
    data = photo(7)
    upload = open_upload(client, token, job["id"], "late.png", data, chunk_size=CHUNK).json()
    assert put_chunk(client, token, job["id"], upload, 0, data).status_code == 200
    assert folder(settings, job["id"], "staging") == ["000000"]
    refused = client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(token))
    assert refused.status_code == 409 and "late.png" in refused.json()["detail"]
    gone = client.delete(f"/v1/jobs/{job['id']}/uploads/{upload['id']}", headers=auth(token))
    assert gone.status_code == 204 and folder(settings, job["id"], "staging") == []
    committed = client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(token))
    assert committed.status_code == 200 and committed.json()["state"] == "queued"

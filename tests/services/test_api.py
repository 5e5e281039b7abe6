"""The jobs API through FastAPI's TestClient, on SQLite and a directory store; one test runs
a real driver process through the dispatcher (photos COLMAP cannot match: a fast failure)."""

import io
import time
import zipfile

import numpy as np
import pytest
from fastapi.testclient import TestClient
from PIL import Image

from services.api.app import create_app
from services.job_database import JobRepository, create_schema, make_engine
from services.settings import Settings


def jpeg(seed: int, size=(64, 48)) -> bytes:
    rng = np.random.default_rng(seed)
    buffer = io.BytesIO()
    pixels = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
    Image.fromarray(pixels).save(buffer, "JPEG")
    return buffer.getvalue()


def zipped(entries: dict[str, bytes]) -> bytes:
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_DEFLATED) as archive:
        for name, data in entries.items():
            archive.writestr(name, data)
    return buffer.getvalue()


def make_settings(tmp_path, **extra) -> Settings:
    return Settings(data_dir=tmp_path / "data", max_file_bytes=2_000_000, **extra)


def keys(settings: Settings) -> tuple[str, str, str]:
    engine = make_engine(settings.database)
    create_schema(engine)
    repository = JobRepository(engine)
    tokens = tuple(repository.create_key(name, admin=name == "admin")[1] for name in "ab")
    admin = repository.create_key("admin", admin=True)[1]
    engine.dispose()
    return (*tokens, admin)


@pytest.fixture
def api(tmp_path):
    settings = make_settings(tmp_path)
    a, b, admin = keys(settings)
    with TestClient(create_app(settings, dispatch=False)) as client:
        yield client, {"a": a, "b": b, "admin": admin}, settings


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def new_job(client, token, **body) -> dict:
    response = client.post("/v1/jobs", json={"preset": "tiny", **body}, headers=auth(token))
    assert response.status_code == 201, response.text
    return response.json()


def put_files(client, token, job_id, files: dict[str, bytes]):
    parts = [("files", (name, data, "application/octet-stream")) for name, data in files.items()]
    return client.put(f"/v1/jobs/{job_id}/files", files=parts, headers=auth(token))


def test_keys_are_required_and_jobs_are_private(api):
    client, tokens, _ = api
    assert client.get("/v1/jobs").status_code == 401
    assert client.get("/v1/jobs", headers=auth("kiln_wrong")).status_code == 401
    job = new_job(client, tokens["a"])
    assert client.get(f"/v1/jobs/{job['id']}", headers=auth(tokens["a"])).status_code == 200
    other = client.get(f"/v1/jobs/{job['id']}", headers=auth(tokens["b"]))
    assert other.status_code == 404 and "no job" in other.json()["detail"]
    assert client.get(f"/v1/jobs/{job['id']}", headers=auth(tokens["admin"])).status_code == 200
    assert client.get("/v1/jobs", headers=auth(tokens["b"])).json()["total"] == 0
    assert client.get("/v1/jobs/nope", headers=auth(tokens["a"])).status_code == 404


def test_create_checks_the_configuration_and_is_idempotent(api):
    client, tokens, _ = api
    bad = client.post("/v1/jobs", json={"preset": "huge"}, headers=auth(tokens["a"]))
    assert bad.status_code == 422 and "unknown preset" in bad.json()["detail"]
    bad = client.post("/v1/jobs", json={"overrides": ["field.steps=-1"]}, headers=auth(tokens["a"]))
    assert bad.status_code == 422 and "field.steps" in bad.json()["detail"]
    first = new_job(client, tokens["a"], idempotency_key="k1")
    again = new_job(client, tokens["a"], idempotency_key="k1")
    assert first["id"] == again["id"] and first["state"] == "uploading"


def test_upload_photos_and_a_zip_then_commit(api):
    client, tokens, settings = api
    job = new_job(client, tokens["a"])
    response = put_files(client, tokens["a"], job["id"], {"a.jpg": jpeg(0), "b.jpg": jpeg(1)})
    assert response.status_code == 200, response.text
    archive = zipped({"set/c.jpg": jpeg(2), "other/c.jpg": jpeg(3), "__MACOSX/._c.jpg": b"x"})
    response = put_files(client, tokens["a"], job["id"], {"more.zip": archive})
    assert response.status_code == 200, response.text
    body = response.json()
    assert [f["name"] for f in body["stored"]] == ["c.jpg", "c-2.jpg"]
    assert body["upload_files"] == 4
    committed = client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(tokens["a"]))
    assert committed.status_code == 200 and committed.json()["state"] == "queued"
    closed = put_files(client, tokens["a"], job["id"], {"d.jpg": jpeg(4)})
    assert closed.status_code == 409
    store = settings.data_dir / "store" / "jobs" / job["id"] / "upload"
    assert sorted(p.name for p in store.iterdir()) == [
        "a.jpg", "b.jpg", "c-2.jpg", "c.jpg", "done.json"
    ]  # fmt: skip


@pytest.mark.parametrize(
    ("files", "status", "message"),
    [
        ({"notes.jpg": b"not a photo at all"}, 422, "not a photo"),
        ({"cut.jpg": jpeg(0)[:200]}, 422, "not a photo"),
        ({"big.jpg": b"\xff" * 2_000_001}, 413, "larger than the limit"),
        ({"x.zip": b"PK\x03\x04 broken"}, 422, "not a valid zip"),
        ({"x.zip": zipped({"../evil.jpg": jpeg(0)})}, 422, "unsafe path"),
        ({"x.zip": zipped({"/abs.jpg": jpeg(0)})}, 422, "unsafe path"),
        ({"x.zip": zipped({"bomb.jpg": b"\0" * 1_900_000})}, 413, "zip bomb"),
    ],
)
def test_refused_uploads_say_why_and_leave_nothing(api, files, status, message):
    client, tokens, settings = api
    job = new_job(client, tokens["a"])
    good = put_files(client, tokens["a"], job["id"], {"keep.jpg": jpeg(9)})
    assert good.status_code == 200
    response = put_files(client, tokens["a"], job["id"], files)
    assert response.status_code == status and message in response.json()["detail"]
    folder = settings.data_dir / "store" / "jobs" / job["id"] / "upload"
    assert sorted(p.name for p in folder.iterdir()) == ["keep.jpg"]
    status_now = client.get(f"/v1/jobs/{job['id']}", headers=auth(tokens["a"])).json()
    assert status_now["upload_files"] == 1


def test_zip_with_a_symlink_is_refused(api):
    client, tokens, _ = api
    job = new_job(client, tokens["a"])
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as archive:
        link = zipfile.ZipInfo("link.jpg")
        link.external_attr = 0o120777 << 16
        archive.writestr(link, "/etc/passwd")
    response = put_files(client, tokens["a"], job["id"], {"x.zip": buffer.getvalue()})
    assert response.status_code == 422 and "symbolic link" in response.json()["detail"]


def test_commit_needs_three_photos_and_cancel_and_delete(api):
    client, tokens, settings = api
    job = new_job(client, tokens["a"])
    put_files(client, tokens["a"], job["id"], {"a.jpg": jpeg(0)})
    response = client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(tokens["a"]))
    assert response.status_code == 422 and "at least 3" in response.json()["detail"]
    cancelled = client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth(tokens["a"]))
    assert cancelled.json()["state"] == "cancelled"
    again = client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth(tokens["a"]))
    assert again.status_code == 409
    assert client.delete(f"/v1/jobs/{job['id']}", headers=auth(tokens["b"])).status_code == 404
    assert client.delete(f"/v1/jobs/{job['id']}", headers=auth(tokens["a"])).status_code == 204
    assert not (settings.data_dir / "store" / "jobs" / job["id"]).exists()
    assert client.get(f"/v1/jobs/{job['id']}", headers=auth(tokens["a"])).status_code == 404


def test_artifacts_are_listed_and_downloaded_and_paths_are_checked(api):
    client, tokens, _ = api
    job = new_job(client, tokens["a"])
    photo = jpeg(5)
    put_files(client, tokens["a"], job["id"], {"p.jpg": photo})
    listed = client.get(f"/v1/jobs/{job['id']}/artifacts", headers=auth(tokens["a"])).json()
    assert listed == [{"key": "upload/p.jpg", "size": len(photo)}]
    got = client.get(f"/v1/jobs/{job['id']}/artifacts/upload/p.jpg", headers=auth(tokens["a"]))
    assert got.status_code == 200 and got.content == photo
    missing = client.get(f"/v1/jobs/{job['id']}/artifacts/nope.bin", headers=auth(tokens["a"]))
    assert missing.status_code == 404
    sneaky = client.get(
        f"/v1/jobs/{job['id']}/artifacts/upload/%2E%2E/%2E%2E/x", headers=auth(tokens["a"])
    )
    assert sneaky.status_code in (404, 422)
    assert client.get(f"/v1/jobs/{job['id']}/timings", headers=auth(tokens["a"])).status_code == 404


def test_a_job_runs_in_a_driver_process_and_fails_with_its_stage(tmp_path):
    """Three random-noise photos: ingest passes, COLMAP cannot match them, so the job fails
    in `poses`, with COLMAP's reason, through the real dispatcher and driver process."""
    settings = make_settings(tmp_path)
    token, _, _ = keys(settings)
    with TestClient(create_app(settings)) as client:
        job = new_job(client, token)
        put_files(client, token, job["id"], {f"n{k}.jpg": jpeg(k, (160, 120)) for k in range(3)})
        assert client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(token)).status_code == 200
        deadline = time.monotonic() + 240
        while time.monotonic() < deadline:
            status = client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).json()
            if status["state"] in ("succeeded", "failed", "cancelled"):
                break
            time.sleep(0.5)
        table = client.get(f"/v1/jobs/{job['id']}/timings?format=md", headers=auth(token))
    assert status["state"] == "failed", status
    assert status["error_stage"] == "poses" and status["error"]
    assert status["started_at"] and status["finished_at"]
    assert table.status_code == 200 and "| ingest | ran |" in table.text
    assert "| poses | failed |" in table.text


def test_the_job_byte_limit_refuses_a_request_and_keeps_nothing_of_it(tmp_path):
    photos = {f"p{k}.jpg": jpeg(k) for k in range(3)}
    limit = len(photos["p0.jpg"]) + len(photos["p1.jpg"]) + 10
    settings = make_settings(tmp_path, max_upload_bytes=limit)
    token, _, _ = keys(settings)
    with TestClient(create_app(settings, dispatch=False)) as client:
        job = new_job(client, token)
        first = {name: photos[name] for name in ("p0.jpg", "p1.jpg")}
        assert put_files(client, token, job["id"], first).status_code == 200
        response = put_files(client, token, job["id"], {"p2.jpg": photos["p2.jpg"]})
        assert response.status_code == 413 and "would pass" in response.json()["detail"]
        status = client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).json()
    assert status["upload_files"] == 2 and status["upload_bytes"] == limit - 10
    folder = settings.data_dir / "store" / "jobs" / job["id"] / "upload"
    assert sorted(p.name for p in folder.iterdir()) == ["p0.jpg", "p1.jpg"]

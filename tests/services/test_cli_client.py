"""`kiln submit / status / fetch` against the API over real HTTP (uvicorn on 127.0.0.1)."""

import hashlib
import io
import json
import socket
import threading
import time

import httpx
import numpy as np
import pytest
import uvicorn
from PIL import Image

from services.api.app import create_app
from services.chunked_uploads import MIN_CHUNK_BYTES
from services.cli.main import main
from tests.services.test_api import jpeg, keys, make_settings


@pytest.fixture
def server(tmp_path):
    settings = make_settings(tmp_path)
    token, other, _ = keys(settings)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = uvicorn.Config(
        create_app(settings, dispatch=False), host="127.0.0.1", port=port, log_level="warning"
    )
    instance = uvicorn.Server(config)
    thread = threading.Thread(target=instance.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not instance.started and time.monotonic() < deadline:
        time.sleep(0.05)
    assert instance.started
    yield f"http://127.0.0.1:{port}", token, other
    instance.should_exit = True
    thread.join(timeout=10)


def last_json(capsys) -> dict:
    return json.loads(capsys.readouterr().out.strip().splitlines()[-1])


def test_submit_status_and_fetch_over_http(server, tmp_path, capsys):
    url, token, other = server
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(4):
        (photos / f"p{k}.jpg").write_bytes(jpeg(k))
    common = ["--server", url, "--key", token]
    assert main(["submit", str(photos), "--preset", "tiny", "--json", *common]) == 0
    job = last_json(capsys)
    assert job["state"] == "queued" and job["upload_files"] == 4
    assert main(["status", job["id"], "--json", *common]) == 0
    assert last_json(capsys)["id"] == job["id"]
    out = tmp_path / "fetched"
    assert main(["fetch", job["id"], "--all", "-o", str(out), *common]) == 0
    for k in range(4):
        fetched = (out / "upload" / f"p{k}.jpg").read_bytes()
        original = (photos / f"p{k}.jpg").read_bytes()
        assert hashlib.sha256(fetched).digest() == hashlib.sha256(original).digest()
    # another key sees nothing; a bad key and a refused photo exit 2 with the server's message
    assert main(["status", job["id"], "--server", url, "--key", other]) == 2
    assert "no job" in capsys.readouterr().err
    (photos / "bad.jpg").write_bytes(b"this is text")
    assert main(["submit", str(photos), *common]) == 2
    assert "bad.jpg is not a photo" in capsys.readouterr().err


def test_an_unreachable_server_is_a_clear_error(capsys):
    assert main(["status", "x", "--server", "http://127.0.0.1:9", "--key", "k"]) == 2
    assert "cannot reach the Kiln server" in capsys.readouterr().err


def test_submit_with_job_continues_an_upload_that_stopped(server, tmp_path, capsys):
    """Two photos were stored and a third was cut off after its first chunk: `--job` sends
    only what is missing (the server's byte count says so), then commits."""
    url, token, _ = server
    photos = tmp_path / "photos"
    photos.mkdir()
    for k in range(2):
        (photos / f"p{k}.jpg").write_bytes(jpeg(k))
    (photos / "big.png").write_bytes(noise_png(2))
    (photos / "late.jpg").write_bytes(jpeg(3))
    headers = {"Authorization": f"Bearer {token}"}
    with httpx.Client(base_url=url, headers=headers) as http:
        job = http.post("/v1/jobs", json={"preset": "tiny"}).json()
        base = f"/v1/jobs/{job['id']}"
        for k in range(2):
            files = [("files", (f"p{k}.jpg", (photos / f"p{k}.jpg").read_bytes()))]
            assert http.put(f"{base}/files", files=files).status_code == 200
        data = (photos / "big.png").read_bytes()
        body = {"name": "big.png", "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
        upload = http.post(f"{base}/uploads", json={**body, "chunk_size": MIN_CHUNK_BYTES}).json()
        assert upload["chunks"] == 3
        put = http.put(f"{upload['links']['self']}/chunks/0", content=data[:MIN_CHUNK_BYTES])
        assert put.status_code == 200
        before = chunked_bytes(http)
        args = ["submit", str(photos), "--job", job["id"], "--json", "--server", url]
        assert main([*args, "--key", token]) == 0
        after = chunked_bytes(http)
        stored = {f["name"]: f["sha256"] for f in http.get(f"{base}/files").json()}
    assert last_json(capsys)["state"] == "queued"
    late = (photos / "late.jpg").read_bytes()
    assert after - before == len(data) - MIN_CHUNK_BYTES + len(late)
    assert stored == {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in photos.iterdir()}


def noise_png(seed: int) -> bytes:
    """About 37 KB that do not compress: three chunks of 16 KiB."""
    pixels = np.random.default_rng(seed).integers(0, 255, (96, 128, 3), dtype=np.uint8)
    buffer = io.BytesIO()
    Image.fromarray(pixels).save(buffer, "PNG")
    return buffer.getvalue()


def chunked_bytes(http) -> float:
    for line in http.get("/metrics").text.splitlines():
        if line.startswith('kiln_upload_bytes_total{via="chunked"}'):
            return float(line.split()[-1])
    return 0.0

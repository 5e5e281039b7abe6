"""`kiln submit / status / fetch` against the API over real HTTP (uvicorn on 127.0.0.1)."""

import hashlib
import json
import socket
import threading
import time

import pytest
import uvicorn

from services.api.app import create_app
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

"""Signed viewer links and the /viewer routes: a key's succeeded job gets a link that opens its
page and scene without the key; other jobs, forged, expired or missing tokens are refused."""

from __future__ import annotations

import base64
import socket
import tempfile
import threading
import time
import urllib.parse
import uuid
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient

from pipeline.gltf_export import encode_glb, gzip_bytes
from pipeline.sample_asset import sample_asset
from pipeline.viewer_bundle import viewer_html
from services.api.app import create_app
from services.api.routes.viewer import storage_link
from services.job_database import JobRepository, create_schema, make_engine
from services.viewer_links import LinkRefused, load_secret, sign, verify
from workers.artifact_store import open_store
from workers.headless_chromium import Chromium
from workers.s3_store import S3Store
from workers.stage_manifest import job_key

SECRET = b"test-secret"
pytestmark = pytest.mark.usefixtures("aws_env")


def test_a_token_opens_its_job_until_it_expires():
    token, expiry = sign(SECRET, "job1", ttl_s=60, now=1000.0)
    assert expiry == 1060
    verify(SECRET, "job1", token, now=1059.0)
    with pytest.raises(LinkRefused, match="expired"):
        verify(SECRET, "job1", token, now=1061.0)
    with pytest.raises(LinkRefused, match="not valid for this job"):
        verify(SECRET, "job2", token, now=1001.0)
    with pytest.raises(LinkRefused, match="not valid"):
        verify(b"another-secret", "job1", token, now=1001.0)
    later = f"{expiry + 10_000}.{token.split('.')[1]}"  # a stretched expiry breaks the signature
    with pytest.raises(LinkRefused, match="not valid"):
        verify(SECRET, "job1", later, now=1001.0)
    for bad in (None, "", "abc", "12.", ".sig"):
        with pytest.raises(LinkRefused):
            verify(SECRET, "job1", bad, now=1001.0)


def test_the_generated_secret_is_kept_private_and_reused(tmp_path):
    first = load_secret(None, tmp_path)
    assert load_secret(None, tmp_path) == first and len(first) == 64
    assert (tmp_path / "viewer-secret").stat().st_mode & 0o077 == 0
    assert load_secret("configured", tmp_path) == b"configured"


@pytest.fixture(scope="module")
def scene_bytes():
    return gzip_bytes(encode_glb(sample_asset(views=2, width=64, height=48)))


def prepare(tmp_path, scene_bytes):
    """Settings, the owner's and another key, a succeeded job with its export, a job still
    uploading."""
    from services.settings import Settings

    settings = Settings(data_dir=tmp_path / "data")
    engine = make_engine(settings.database)
    create_schema(engine)
    repository = JobRepository(engine)
    owner = repository.create_key("owner")
    other = repository.create_key("other")[1]
    done = repository.create_job(owner[0].id, "bakedsdf", "tiny", [], None)
    pending = repository.create_job(owner[0].id, "bakedsdf", "tiny", [], None)
    repository.commit(done.id)
    assert repository.claim_next("test-worker").id == done.id
    repository.finish(done.id, "succeeded")
    store = open_store(settings.store)
    store.put_bytes(job_key(done.id, "export/scene.glb.gz"), scene_bytes)
    store.put_bytes(job_key(done.id, "export/viewer/index.html"), viewer_html().encode())
    engine.dispose()
    return settings, owner[1], other, done.id, pending.id


@pytest.fixture
def service(tmp_path, scene_bytes):
    settings, *rest = prepare(tmp_path, scene_bytes)
    with TestClient(create_app(settings, dispatch=False)) as client:
        yield client, *rest


def auth(token: str) -> dict:
    return {"Authorization": f"Bearer {token}"}


def test_a_link_opens_the_page_and_the_scene_without_a_key(service, scene_bytes):
    client, owner, _, job, _ = service
    link = client.get(f"/v1/jobs/{job}/viewer", headers=auth(owner))
    assert link.status_code == 200, link.text
    assert link.json()["url"].startswith(f"/viewer/{job}?token=")
    assert link.json()["storage_url"] is None  # the directory store presigns nothing
    redirect = client.get(link.json()["url"], follow_redirects=False)
    assert redirect.status_code == 307
    target = urllib.parse.urlsplit(redirect.headers["location"])
    assert target.path == f"/viewer/{job}/index.html"
    query = urllib.parse.parse_qs(target.query)
    page = client.get(redirect.headers["location"])
    assert page.status_code == 200 and "text/html" in page.headers["content-type"]
    assert page.text == viewer_html()
    scene_url = urllib.parse.urljoin(f"/viewer/{job}/index.html", query["scene"][0])
    scene = client.get(scene_url)
    assert scene.status_code == 200 and scene.content == scene_bytes
    job_status = client.get(f"/v1/jobs/{job}", headers=auth(owner)).json()
    assert job_status["links"]["viewer"] == f"/v1/jobs/{job}/viewer"


def test_links_are_refused_for_other_keys_unfinished_jobs_and_bad_tokens(service):
    client, owner, other, job, pending = service
    assert client.get(f"/v1/jobs/{job}/viewer", headers=auth(other)).status_code == 404
    assert client.get(f"/v1/jobs/{job}/viewer").status_code == 401
    unfinished = client.get(f"/v1/jobs/{pending}/viewer", headers=auth(owner))
    assert unfinished.status_code == 409 and "uploading" in unfinished.json()["detail"]
    token = client.get(f"/v1/jobs/{job}/viewer", headers=auth(owner)).json()["url"].split("=")[1]
    for path in ("", "/index.html", "/scene.glb.gz"):
        missing = client.get(f"/viewer/{job}{path}", follow_redirects=False)
        assert missing.status_code == 403 and "GET /v1/jobs" in missing.json()["detail"]
        forged = client.get(f"/viewer/{pending}{path}?token={token}", follow_redirects=False)
        assert forged.status_code == 403 and "not valid for this job" in forged.json()["detail"]


def test_a_browser_follows_the_link_to_the_drawn_scene(tmp_path, scene_bytes, chromium_executable):
    """Over real HTTP: the redirect, the page and the token-carrying scene request."""
    settings, owner, _, job, _ = prepare(tmp_path, scene_bytes)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    app = create_app(settings, dispatch=False)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        base = f"http://127.0.0.1:{port}"
        with httpx.Client(base_url=base, trust_env=False) as http:
            link = http.get(f"/v1/jobs/{job}/viewer", headers=auth(owner)).json()["url"]
        with Chromium(320, 240, chromium_executable) as browser:
            page = browser.open(base + link)
            faces = page.evaluate("kiln.ready.then(() => kiln.faces)")
            drawn = page.evaluate("kiln.frame(), kiln.readPixels()")
    finally:
        server.should_exit = True
        thread.join(timeout=10)
    assert faces == 33320
    pixels = np.frombuffer(base64.b64decode(drawn["data"]), np.uint8)
    assert pixels.reshape(drawn["height"], drawn["width"], 3).std() > 10  # a picture, not a blank


def test_an_object_storage_link_opens_the_scene_from_s3(
    moto_endpoint, scene_bytes, chromium_executable
):
    """S3 backend: the presigned page finds the presigned scene in its #fragment."""
    store = S3Store(
        f"kiln-viewer-{uuid.uuid4().hex[:8]}",
        "kiln",
        endpoint_url=moto_endpoint,
        create_bucket=True,
    )
    store.put_bytes(job_key("j1", "export/scene.glb.gz"), scene_bytes)
    store.put_bytes(job_key("j1", "export/viewer/index.html"), viewer_html().encode())
    link = storage_link(store, "j1", 600)
    assert link.startswith(moto_endpoint) and "#scene=" in link
    with Chromium(320, 240, chromium_executable) as browser:
        page = browser.open(link)
        assert page.evaluate("kiln.ready.then(() => kiln.faces)") == 33320
    assert storage_link(open_store((Path(tempfile.mkdtemp()) / "s").as_uri()), "j1", 600) is None

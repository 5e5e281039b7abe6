"""One whole job over real HTTP: uvicorn on 127.0.0.1 with its dispatcher, the bundled sample
uploaded in chunks (one chunk dropped and sent again after the status call, one sent twice),
committed, run at `tiny` by a real driver process on a local Ray, the glb downloaded, and the
checksums compared end to end. The dashboard's test reads the same finished job in headless
Chromium. One real job for the module: about 2-3 minutes on 2 cores."""

import gzip
import hashlib
import shutil
import socket
import threading
import time
from pathlib import Path

import httpx
import pytest
import uvicorn
from prometheus_client.parser import text_string_to_metric_families

from services.api.app import create_app
from services.chunked_uploads import MIN_CHUNK_BYTES
from services.settings import Settings
from tests.conftest import unavailable
from tests.services.test_api import keys
from workers.stage_timings import format_bytes, format_seconds

JOB_TIMEOUT_S = 600
# `tiny` made lighter still: this module checks the protocol, the checksums, the metrics and
# the dashboard, not the scene's quality (tests/workers/test_job_driver.py does).
LIGHT = ["field.steps=100", "mesh.resolution=97", "appearance.steps=100"]
DROPPED, REPEATED = ("view_000.jpg", 1), ("view_001.jpg", 0)  # (photo, chunk index)


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    """(base URL, API key, data dir) of a live API with its dispatcher."""
    root = tmp_path_factory.mktemp("e2e")
    settings = Settings(data_dir=root / "data")
    token, _, _ = keys(settings)
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", token, settings.data_dir
    server.should_exit = True
    thread.join(timeout=30)


def chunks_of(data: bytes, size: int) -> list[bytes]:
    return [data[i : i + size] for i in range(0, len(data), size)]


@pytest.fixture(scope="module")
def finished(service, tmp_path_factory):
    """The sample through the whole protocol; what each step answered, for the tests."""
    from pipeline.sample_scene import write_sample

    url, token, _ = service
    sample = tmp_path_factory.mktemp("sample")
    write_sample(sample, views=24, width=320, height=240, supersample=1)
    photos = {p.name: p.read_bytes() for p in sorted((sample / "images").iterdir())}
    seen: dict = {"puts": 0}
    with httpx.Client(
        base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=60
    ) as http:
        job = http.post("/v1/jobs", json={"preset": "tiny", "overrides": LIGHT}).json()
        base = f"/v1/jobs/{job['id']}"
        for name, data in photos.items():
            body = {"name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()}
            upload = http.post(f"{base}/uploads", json={**body, "chunk_size": MIN_CHUNK_BYTES})
            assert upload.status_code == 201, upload.text
            upload = upload.json()
            assert upload["chunks"] >= 2, "the sample's photos should span 2+ chunks"
            for index, piece in enumerate(chunks_of(data, upload["chunk_size"])):
                if (name, index) == DROPPED:
                    continue  # lost on the way
                times = 2 if (name, index) == REPEATED else 1
                for _ in range(times):
                    put = http.put(f"{upload['links']['self']}/chunks/{index}", content=piece)
                    assert put.status_code == 200, put.text
                    seen["puts"] += 1
            done = http.post(upload["links"]["complete"])
            if name == DROPPED[0]:
                seen["early_complete"] = done
                seen["status"] = http.get(upload["links"]["self"]).json()
                for index in seen["status"]["missing"]:
                    piece = chunks_of(data, upload["chunk_size"])[index]
                    put = http.put(f"{upload['links']['self']}/chunks/{index}", content=piece)
                    assert put.status_code == 200, put.text
                done = http.post(upload["links"]["complete"])
            assert done.status_code == 200, done.text
            seen.setdefault("stored", {})[name] = done.json()["stored"][0]
        seen["committed"] = http.post(f"{base}/commit").json()
        deadline = time.monotonic() + JOB_TIMEOUT_S
        while (status := http.get(base).json())["state"] not in ("succeeded", "failed"):
            assert time.monotonic() < deadline, f"the job did not finish: {status}"
            time.sleep(2)
        seen["job"] = status
        seen["timings"] = http.get(f"{base}/timings").json()
        seen["artifacts"] = {a["key"]: a["size"] for a in http.get(f"{base}/artifacts").json()}
        seen["glb"] = http.get(f"{base}/artifacts/export/scene.glb").content
        seen["glb_gz"] = http.get(f"{base}/artifacts/export/scene.glb.gz").content
        seen["export_manifest"] = http.get(f"{base}/artifacts/export/done.json").json()
        seen["upload_manifest"] = http.get(f"{base}/artifacts/upload/done.json").json()
        seen["metrics"] = http.get("/metrics").text
    seen["photos"] = photos
    return seen


def samples(text: str) -> dict[tuple, float]:
    return {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def test_the_sample_uploaded_in_chunks_runs_to_a_verified_glb(finished):
    photos = finished["photos"]
    # the dropped chunk: complete refused, naming it; the status call said where to continue
    early = finished["early_complete"]
    assert early.status_code == 409 and "(1)" in early.json()["detail"]
    assert finished["status"]["missing"] == [DROPPED[1]]
    # what the server stored is byte for byte what was sent, the repeated chunk included
    for name, data in photos.items():
        assert finished["stored"][name] == {
            "name": name, "size": len(data), "sha256": hashlib.sha256(data).hexdigest()
        }  # fmt: skip
    uploaded = finished["upload_manifest"]["outputs"]
    assert {k.removeprefix("upload/"): v["sha256"] for k, v in uploaded.items()} == {
        name: hashlib.sha256(data).hexdigest() for name, data in photos.items()
    }
    assert not any(key.startswith("staging/") for key in finished["artifacts"])
    # the job ran every stage, and the glb it made arrives intact
    job = finished["job"]
    assert job["state"] == "succeeded", job
    assert finished["committed"]["upload_files"] == len(photos)
    assert [r["status"] for r in finished["timings"]["stages"]] == ["ran"] * 9
    glb, outputs = finished["glb"], finished["export_manifest"]["outputs"]
    assert glb[:4] == b"glTF" and len(glb) == finished["artifacts"]["export/scene.glb"]
    assert hashlib.sha256(glb).hexdigest() == outputs["export/scene.glb"]["sha256"]
    gz = finished["glb_gz"]
    assert hashlib.sha256(gz).hexdigest() == outputs["export/scene.glb.gz"]["sha256"]
    assert gzip.decompress(gz) == glb
    field = next(r for r in finished["timings"]["stages"] if r["stage"] == "field")
    curve = field["figures"]["curve"]
    assert curve["step"] and len(curve["step"]) == len(curve["loss"]) == len(curve["psnr"])


def test_metrics_saw_the_job_its_stages_and_its_bytes(finished):
    scraped = samples(finished["metrics"])
    assert scraped[("kiln_jobs", (("state", "succeeded"),))] == 1
    assert scraped[("kiln_queue_wait_seconds_count", ())] == 1
    for row in finished["timings"]["stages"]:
        labels = (("method", "bakedsdf"), ("stage", row["stage"]))
        assert scraped[("kiln_stage_duration_seconds_count", labels)] == 1
        assert scraped[("kiln_stage_duration_seconds_sum", labels)] == pytest.approx(row["wall_s"])
    sent = sum(map(len, finished["photos"].values())) + MIN_CHUNK_BYTES  # + the repeat
    assert scraped[("kiln_upload_bytes_total", (("via", "chunked"),))] == sent
    puts = (("method", "PUT"), ("route", "/v1/jobs/{job_id}/uploads/{upload_id}/chunks/{index}"))
    assert scraped[("kiln_http_request_duration_seconds_count", puts)] == finished["puts"] + 1


def save_shot(path: Path) -> None:
    shots = Path("/tmp/kiln-shots")
    shots.mkdir(exist_ok=True)
    shutil.copy(path, shots / path.name)


ROWS_JS = """[...document.querySelectorAll('#stages tbody tr, #stages tfoot tr')].map(row =>
  Object.fromEntries([...row.cells].map(c => [c.dataset.field, c.textContent])))"""
BARS_JS = """[...document.querySelectorAll('#shares rect')].map(r =>
  [r.dataset.stage, r.dataset.kind, Number(r.dataset.share)])"""
JOB_JS = """Object.fromEntries([...document.querySelector('#jobs tr[data-job-id="%s"]').cells]
  .map(c => [c.dataset.field, c.textContent.trim()]))"""


def expected_row(row: dict, stage: str, status: str) -> dict:
    share, hours = row["share"], row["reference_hours"]
    return {
        "stage": stage,
        "status": status,
        "wall": format_seconds(row["wall_s"]),
        "cpu": format_seconds(row["cpu_s"]),
        "peak": format_bytes(row["peak_rss_bytes"]),
        "share": "-" if share is None else f"{100 * share:.1f} %",
        "reference": "-" if hours is None else f"{hours:.1f}",
    }


def test_the_dashboard_shows_the_apis_numbers_in_headless_chromium(service, finished, tmp_path):
    from workers.headless_chromium import find_chromium

    if find_chromium() is None:
        unavailable("no Chromium for the dashboard's test (make install puts one in)")
    url, token, _ = service
    check_dashboard(url, token, finished["job"], finished["timings"], tmp_path / "dashboard.png")


def check_dashboard(url: str, token: str, job: dict, timings: dict, shot: Path) -> None:
    """The dashboard in headless Chromium shows `job` and its `timings` as the API gave them."""
    from workers.headless_chromium import Chromium

    with Chromium(width=1280, height=1000) as browser:
        page = browser.open(f"{url}/dashboard?refresh=1&key={token}#job={job['id']}")
        page.wait_for("!!document.querySelector('#stages tbody tr[data-stage=\"field\"]')")
        # the key moved from the address bar into the browser's storage
        assert page.evaluate("location.search") == "?refresh=1"
        assert page.evaluate("localStorage.getItem('kiln.apiKey')") == token
        page.wait_for("window.kilnDashboard.refreshes >= 3", timeout=30)  # it refreshes itself
        page.screenshot(shot)
        save_shot(shot)
        rows = page.evaluate(ROWS_JS)
        bars = page.evaluate(BARS_JS)
        listed = page.evaluate(JOB_JS % job["id"])
        points = page.evaluate("document.querySelector('#psnr-curve polyline').dataset.points")
        assert page.evaluate("window.kilnDashboard.error") is None
        # the job's viewer, through the signed link the dashboard shows
        viewer_url = page.wait_for(
            "!document.getElementById('detail-viewer').hidden && "
            "document.getElementById('detail-viewer').href"
        )
        viewer = browser.open(viewer_url)
        faces = viewer.evaluate("kiln.ready.then(() => kiln.faces)", timeout=60)
        # a page opened later finds the key it kept; forgetting it asks for one again
        again = browser.open(f"{url}/dashboard")
        again.wait_for(f"!!document.querySelector('#jobs tr[data-job-id=\"{job['id']}\"]')")
        again.evaluate("document.getElementById('forget').click()")
        again.wait_for("!document.getElementById('key-form').hidden")
        assert again.evaluate("localStorage.getItem('kiln.apiKey')") is None
        wrong = browser.open(f"{url}/dashboard?key=kiln_wrong")
        message = wrong.wait_for(
            "!document.getElementById('key-form').hidden && "
            "document.getElementById('key-message').textContent"
        )
    assert "not valid" in message
    stages = timings["stages"]
    assert rows == [expected_row(r, r["stage"], r["status"]) for r in stages] + [
        expected_row(timings["total"], "total", timings["status"])
    ]
    assert listed["state"] == job["state"] and listed["stage"] == (job["stage"] or "-")
    assert listed["percent"] == f"{job['percent']:.0f} %" and listed["preset"] == job["preset"]
    paper = timings["total"]["reference_hours"]
    drawn = [r for r in stages if r["share"] is not None or r["reference_hours"] is not None]
    assert [(b[0], b[1]) for b in bars] == [
        (r["stage"], kind) for r in drawn for kind in ("job", "paper")
    ]
    for (_, kind, share), row in zip(bars, [r for r in drawn for _ in (0, 1)], strict=True):
        want = row["share"] if kind == "job" else (row["reference_hours"] or 0) / paper
        assert share == pytest.approx(want or 0, rel=1e-9)
    field = next(r for r in stages if r["stage"] == "field")
    assert int(points) == len(field["figures"]["curve"]["step"])
    exported = next(r for r in stages if r["stage"] == "export")
    assert faces == exported["figures"]["faces"]

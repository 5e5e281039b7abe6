"""A job's driver killed mid-job, through the real API, dispatcher and driver process: the
dispatcher notices, ends what the dead driver left (its local Ray), requeues the job, and a new
driver resumes from the last complete stage to success. (A driver killed during the field, which
resumes from its last checkpoint, is tests/services/test_cluster_drivers.py's case.)"""

from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

from fastapi.testclient import TestClient

from services.api.app import create_app
from services.job_database import JobRepository, make_engine
from tests.services.test_api import auth, keys, make_settings, new_job, put_files
from tests.services.test_cancel import alive, job_processes
from tests.workers.test_job_driver import SETTINGS, write_sphere_dataset


def wait_for(client, token, job_id, done, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    status: dict = {}
    while time.monotonic() < deadline:
        status = client.get(f"/v1/jobs/{job_id}", headers=auth(token)).json()
        if done(status):
            return status
        time.sleep(0.2)
    raise AssertionError(f"timed out; last status {status}")


def upload(client, token, overrides, folder: Path) -> str:
    """The NeRF dataset in `folder` as a committed job; its id."""
    transforms = json.loads((folder / "transforms.json").read_text())
    for frame in transforms["frames"]:  # uploads keep file names only
        frame["file_path"] = frame["file_path"].rsplit("/", 1)[-1]
    files = {"transforms.json": json.dumps(transforms).encode()}
    files |= {p.name: p.read_bytes() for p in sorted((folder / "images").iterdir())}
    job_id = new_job(client, token, overrides=overrides)["id"]
    assert put_files(client, token, job_id, files).status_code == 200
    assert client.post(f"/v1/jobs/{job_id}/commit", headers=auth(token)).status_code == 200
    return job_id


def test_a_killed_driver_is_restarted_and_resumes_from_the_last_complete_stage(tmp_path):
    folder = write_sphere_dataset(tmp_path / "sphere")
    settings = make_settings(tmp_path)
    token, _, _ = keys(settings)
    with TestClient(create_app(settings)) as client:
        job_id = upload(client, token, SETTINGS, folder)
        # Killed once the field is complete, while the grid is evaluated.
        grid = wait_for(client, token, job_id, lambda s: s["stage"] == "grid", 300)
        assert grid["state"] == "running", grid
        driver = client.app.state.dispatcher.running[job_id].driver.process.pid
        first = job_processes(client, job_id)
        os.kill(driver, signal.SIGKILL)
        final = wait_for(
            client, token, job_id, lambda s: s["state"] not in ("queued", "running"), 400
        )
        assert final["state"] == "succeeded", final
        timings = client.get(f"/v1/jobs/{job_id}/timings", headers=auth(token)).json()
    statuses = {row["stage"]: row["status"] for row in timings["stages"]}
    assert statuses["ingest"] == statuses["poses"] == statuses["field"] == "cached"
    assert {statuses[s] for s in ("grid", "mesh", "export", "evaluate")} == {"ran"}
    # Nothing the first driver started outlived it (its raylet, GCS and workers).
    assert not alive(first), alive(first)
    engine = make_engine(settings.database)
    try:
        assert JobRepository(engine).job(job_id).attempts == 2
    finally:
        engine.dispose()

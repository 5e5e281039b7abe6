"""Cluster mode on a real two-node Ray cluster (a head serving the Ray Jobs API and a second
node, both on 127.0.0.1), through the real API and dispatcher: a job's driver is a Ray job on
the cluster, so stopping the API does not stop it; the next API process follows it again; and
when the driver is killed the job is resubmitted and resumes from its last complete stage (the
field from its last checkpoint); a job cancelled during field training stops all of its Ray work
on the cluster within 10 s."""

from __future__ import annotations

import logging
import os
import signal
import sys
import time
from pathlib import Path

import pytest
from fastapi.testclient import TestClient
from ray.job_submission import JobSubmissionClient
from ray.util.state import list_nodes, list_tasks

from services.api.app import create_app
from services.dispatcher import Dispatcher
from services.job_database import JobRepository, create_schema, make_engine
from tests.services.test_api import auth, keys, make_settings
from tests.services.test_driver_restart import upload, wait_for
from tests.workers.test_fault_tolerance import free_port, start_cluster, stop_cluster
from tests.workers.test_job_driver import SETTINGS, write_sphere_dataset

FIELD_STEPS = 300
CANCEL_WITHIN_S = 10.0


@pytest.fixture(scope="module")
def jobs_address():
    port, dashboard = free_port(), free_port()
    head = (
        "--include-dashboard=true", "--dashboard-host=127.0.0.1",
        f"--dashboard-port={dashboard}", f"--dashboard-agent-listen-port={free_port()}",
    )  # fmt: skip
    try:
        start_cluster(port, head)
        yield f"http://127.0.0.1:{dashboard}"
    finally:
        stop_cluster(port)


def test_a_cluster_driver_outlives_the_api_and_a_killed_one_resumes(tmp_path, jobs_address):
    jobs = JobSubmissionClient(jobs_address)
    assert [node.state for node in list_nodes(address=jobs_address)] == ["ALIVE", "ALIVE"]
    folder = write_sphere_dataset(tmp_path / "sphere")
    settings = make_settings(
        tmp_path, ray_jobs_address=jobs_address, ray_jobs_python=sys.executable
    )
    token, _, _ = keys(settings)
    engine = make_engine(settings.database)
    repository = JobRepository(engine)
    overrides = [*SETTINGS, f"field.steps={FIELD_STEPS}"]

    # The first API process submits the job's driver to the cluster, and stops mid-field.
    with TestClient(create_app(settings)) as client:
        job_id = upload(client, token, overrides, folder)
        wait_for(client, token, job_id, lambda s: s["stage"] == "field", 240)
        first = repository.job(job_id).driver_id
    assert first == f"kiln-{job_id}-1"
    released = repository.job(job_id)
    assert (released.state, released.worker_id) == ("running", None), released
    assert str(jobs.get_job_status(first)) in ("RUNNING", "JobStatus.RUNNING")

    # The next one follows the same Ray job (no second driver), then the driver is killed.
    with TestClient(create_app(settings)) as client:
        # (It replays the driver's log from the start: the field's own percent is awaited.)
        wait_for(client, token, job_id, lambda s: s["stage"] == "field" and s["percent"] >= 30, 240)
        assert repository.job(job_id).attempts == 1
        assert client.app.state.dispatcher.running[job_id].driver.id == first
        os.kill(int(jobs.get_job_info(first).driver_info.pid), signal.SIGKILL)
        final = wait_for(
            client, token, job_id, lambda s: s["state"] not in ("queued", "running"), 400
        )
        assert final["state"] == "succeeded", final
        timings = client.get(f"/v1/jobs/{job_id}/timings", headers=auth(token)).json()
        manifest = client.get(
            f"/v1/jobs/{job_id}/artifacts/field/done.json", headers=auth(token)
        ).json()
    job = repository.job(job_id)
    engine.dispose()
    assert job.attempts == 2 and job.driver_id == f"kiln-{job_id}-2"
    first_info = jobs.get_job_info(first)
    assert str(first_info.status).endswith("FAILED") and first_info.driver_exit_code == -9
    assert str(jobs.get_job_status(job.driver_id)).endswith("SUCCEEDED")
    statuses = {row["stage"]: row["status"] for row in timings["stages"]}
    assert statuses["ingest"] == statuses["poses"] == "cached"
    assert {statuses[s] for s in ("field", "grid", "mesh", "export", "evaluate")} == {"ran"}
    resumed = manifest["figures"]["resumed_from"]  # a checkpoint of the killed driver's
    assert 0 < resumed < FIELD_STEPS and resumed % 50 == 0, resumed


def live_tasks(address: str, ray_job_id: str) -> dict[str, int]:
    """The Ray job's tasks that have not ended, {name: worker pid}: as the cluster's state API
    reports them, or whose worker process (both nodes are on this machine) is still alive."""
    # Every one of them: the state API's default limit (100) fills with the job's progress
    # actor calls (four a second) within half a minute, and then may leave the field task out.
    tasks = list_tasks(
        address=address, filters=[("job_id", "=", ray_job_id)], detail=True, limit=10_000
    )
    return {
        f"{task.name} ({task.state})": task.worker_pid
        for task in tasks
        if task.state not in ("FINISHED", "FAILED")
        or (task.worker_pid and Path(f"/proc/{task.worker_pid}").exists())
    }


def test_cancel_on_the_cluster_stops_all_of_the_jobs_ray_work(tmp_path, jobs_address):
    jobs = JobSubmissionClient(jobs_address)
    folder = write_sphere_dataset(tmp_path / "sphere")
    settings = make_settings(
        tmp_path, ray_jobs_address=jobs_address, ray_jobs_python=sys.executable
    )
    token, _, _ = keys(settings)
    engine = make_engine(settings.database)
    with TestClient(create_app(settings)) as client:
        job_id = upload(client, token, [*SETTINGS, "field.steps=100000"], folder)
        wait_for(client, token, job_id, lambda s: s["stage"] == "field" and s["percent"] > 0, 240)
        driver_id = JobRepository(engine).job(job_id).driver_id
        ray_job_id = jobs.get_job_info(driver_id).job_id
        # The state API hears of tasks a moment after they start (their events are batched).
        deadline = time.monotonic() + 60
        while f"{job_id}:field (RUNNING)" not in (training := live_tasks(jobs_address, ray_job_id)):
            assert time.monotonic() < deadline, training
            time.sleep(0.5)
        asked = time.monotonic()
        cancel = client.post(f"/v1/jobs/{job_id}/cancel", headers=auth(token))
        assert cancel.status_code == 200, cancel.text
        while (left := live_tasks(jobs_address, ray_job_id)) and (
            time.monotonic() - asked < CANCEL_WITHIN_S
        ):
            time.sleep(0.5)
        gone_after = time.monotonic() - asked
        final = wait_for(client, token, job_id, lambda s: s["state"] != "running", 15)
    engine.dispose()
    assert not left, left
    assert final["state"] == "cancelled", final
    assert str(jobs.get_job_status(driver_id)).endswith("STOPPED")
    print(f"the job's {len(training)} Ray tasks ended {gone_after:.1f} s after the cancel")


def test_cluster_mode_with_a_directory_store_says_every_node_must_see_it(tmp_path, caplog):
    settings = make_settings(tmp_path, ray_jobs_address="http://127.0.0.1:9")
    engine = make_engine(settings.database)
    create_schema(engine)
    dispatcher = Dispatcher(JobRepository(engine), settings)
    with caplog.at_level(logging.WARNING, logger="kiln.dispatcher"):
        dispatcher.start()
        dispatcher.stop()
    assert "shared filesystem" in caplog.text and settings.store in caplog.text

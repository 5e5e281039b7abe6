"""Cancel during field training, through the real API, dispatcher and driver process: the job
ends `cancelled`, and within 10 s no process it started (the driver, its local Ray's raylet,
GCS and workers, the task training the field) is still alive."""

from __future__ import annotations

import json
import time
from pathlib import Path

from fastapi.testclient import TestClient

from pipeline.sample_scene import write_sample
from services.api.app import create_app
from tests.services.test_api import auth, keys, make_settings, new_job, put_files

CANCEL_WITHIN_S = 10.0


def kiln_processes() -> dict[int, str]:
    """pid -> command line of every process that is a Kiln driver or part of a Ray instance."""
    found = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if "workers.job_process" in command or "/ray/" in command or command.startswith("ray::"):
            found[int(entry.name)] = command.strip()
    return found


def job_processes(client, job_id: str) -> dict[int, int]:
    """The job's driver (the app's dispatcher runs it) and every process descended from it
    (its local Ray's raylet, GCS and workers), as {pid: start time}: other tests' processes
    (the suite runs in several processes at once) are not among them, and a pid the system
    hands out again later is not mistaken for one of them."""
    driver = client.app.state.dispatcher.running[job_id].driver.process.pid
    table = {pid: (ppid, start) for pid, _, ppid, start in _processes()}
    found, frontier = {driver}, [driver]
    while frontier:
        parent = frontier.pop()
        children = [pid for pid, (ppid, _) in table.items() if ppid == parent and pid not in found]
        found.update(children)
        frontier.extend(children)
    return {pid: table[pid][1] for pid in found if pid in table}


def alive(processes: dict[int, int]) -> set[int]:
    """Those of `processes` ({pid: start time}) still running (zombies count as gone)."""
    return {
        pid for pid, state, _, start in _processes() if processes.get(pid) == start and state != "Z"
    }


def _processes():
    """(pid, state, parent pid, start time in clock ticks) of every process."""
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        yield int(entry.name), fields[0], int(fields[1]), int(fields[19])


def test_cancel_during_field_training_stops_all_of_the_jobs_work(tmp_path):
    sample = write_sample(tmp_path / "sample", views=8, width=96, height=72, supersample=1)
    # Uploads keep file names only, so the frames name their images without the folder.
    transforms = json.loads((sample.out_dir / "transforms.json").read_text())
    for frame in transforms["frames"]:
        frame["file_path"] = Path(frame["file_path"]).name
    files = {"transforms.json": json.dumps(transforms).encode()}
    files |= {p.name: p.read_bytes() for p in sample.image_paths}
    settings = make_settings(tmp_path)
    token, _, _ = keys(settings)
    with TestClient(create_app(settings)) as client:
        job = new_job(client, token, overrides=["field.steps=100000"])
        assert put_files(client, token, job["id"], files).status_code == 200
        assert client.post(f"/v1/jobs/{job['id']}/commit", headers=auth(token)).status_code == 200
        deadline = time.monotonic() + 240
        status = {}
        while time.monotonic() < deadline:
            status = client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).json()
            training = status["stage"] == "field" and status["percent"] > 0
            if training or status["state"] not in ("queued", "running"):
                break
            time.sleep(0.2)
        assert status["stage"] == "field" and status["state"] == "running", status
        started = job_processes(client, job["id"])
        assert any("workers.job_process" in kiln_processes().get(p, "") for p in started)
        asked = time.monotonic()
        cancel = client.post(f"/v1/jobs/{job['id']}/cancel", headers=auth(token))
        assert cancel.status_code == 200, cancel.text
        while time.monotonic() - asked < CANCEL_WITHIN_S:
            left = alive(started)
            if not left:
                break
            time.sleep(0.2)
        gone_after = time.monotonic() - asked
        # The dispatcher records the end when it next reaps the driver (every POLL_S).
        while time.monotonic() - asked < CANCEL_WITHIN_S + 5:
            final = client.get(f"/v1/jobs/{job['id']}", headers=auth(token)).json()
            if final["state"] != "running":
                break
            time.sleep(0.2)
    assert not left, {p: kiln_processes().get(p) for p in left}
    assert final["state"] == "cancelled", final
    print(f"all {len(started)} processes of the job gone {gone_after:.1f} s after the cancel")

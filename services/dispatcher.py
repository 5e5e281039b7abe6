"""The dispatcher: queued jobs to drivers, at most `max_concurrent_jobs` at once.

Each claimed job runs as a child process, `python -m workers.job_process` (the API process
never loads JAX or runs a stage), whose JSON lines update the job's stage, percent and
heartbeat in the database. Claiming is an atomic state change in the database
(`JobRepository.claim_next`), so two API replicas never start one job. A job whose driver
stops heartbeating for `heartbeat_timeout_s` (its host died) is requeued and resumes: the
driver skips the stages that completed. A driver killed by a signal before it reported a
result (out of memory, a killed process) is requeued the same way, until the job has had
`driver_runs` drivers; what it left in its process group (its local Ray) is ended first. A
driver that exits with a status of its own is a bug, reported as the job's failure. Cancelling
ends the child with SIGTERM (its Ray tasks are cancelled with it) and, after 5 s, SIGKILL.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.config import resolve
from services.job_database import JobRecord, JobRepository
from services.settings import Settings

log = logging.getLogger("kiln.dispatcher")
POLL_S = 0.5
KILL_AFTER_S = 5.0


@dataclass
class _Running:
    job_id: str
    process: subprocess.Popen
    config_path: Path
    stderr_path: Path
    cancelled: bool = False
    result: dict | None = None
    reader: threading.Thread | None = field(default=None, repr=False)


class Dispatcher:
    """`on_claimed(job)` is called when a driver takes a job, `on_finished(job_id)` when its
    driver has ended and the job's state is recorded (the metrics' hooks)."""

    def __init__(
        self,
        repository: JobRepository,
        settings: Settings,
        worker_id: str = "",
        on_claimed: Callable[[JobRecord], None] | None = None,
        on_finished: Callable[[str], None] | None = None,
    ):
        self.repository, self.settings = repository, settings
        self.on_claimed, self.on_finished = on_claimed, on_finished
        self.worker_id = worker_id or f"{os.uname().nodename}-{os.getpid()}"
        self.running: dict[str, _Running] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> None:
        self._thread = threading.Thread(target=self._loop, name="kiln-dispatcher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop claiming; running drivers are ended (their jobs go back to the queue and
        resume when a dispatcher next runs)."""
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=10)
        with self._lock:
            running = list(self.running.values())
        for run in running:
            _terminate(run.process)
            self.repository.requeue(run.job_id)

    def cancel(self, job_id: str) -> None:
        """End the job's driver if this dispatcher runs it (the caller marked it cancelled)."""
        with self._lock:
            run = self.running.get(job_id)
        if run is not None:
            run.cancelled = True
            _terminate(run.process)

    # --- the loop ---------------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # noqa: BLE001  (the loop must outlive one bad tick)
                log.exception("dispatcher tick failed")
            self._stop.wait(POLL_S)

    def _tick(self) -> None:
        for job_id in self.repository.requeue_stale(self.settings.heartbeat_timeout_s):
            log.warning("job %s lost its driver's heartbeat: requeued", job_id)
        with self._lock:
            running = list(self.running.values())
        for run in running:
            if run.process.poll() is None:
                self.repository.heartbeat(run.job_id)
                if not run.cancelled and self.repository.cancel_requested(run.job_id):
                    run.cancelled = True
                    _terminate(run.process)
            else:
                self._settle(run)
        while len(self.running) < self.settings.max_concurrent_jobs:
            job = self.repository.claim_next(self.worker_id)
            if job is None:
                break
            self._launch(job)
            if self.on_claimed:
                self.on_claimed(job)

    def _launch(self, job: JobRecord) -> None:
        config = resolve(job.preset, method=job.method, assignments=list(job.overrides))
        handle = tempfile.NamedTemporaryFile("w", suffix=".json", prefix="kiln-job-", delete=False)
        with handle:
            handle.write(config.model_dump_json())
        command = [
            sys.executable, "-m", "workers.job_process",
            "--store", self.settings.store, "--job", job.id, "--config", handle.name,
        ]  # fmt: skip
        if job.restart_from:
            command += ["--from-stage", job.restart_from]
        env = dict(os.environ)
        if self.settings.ray_address:
            env["RAY_ADDRESS"] = self.settings.ray_address
        # The driver's stderr (Ray's and Python's complaints, a traceback) is kept per job, so a
        # driver that dies without a result still says why.
        stderr_path = self.settings.data_dir / "drivers" / f"{job.id}.stderr"
        stderr_path.parent.mkdir(parents=True, exist_ok=True)
        with stderr_path.open("wb") as stderr:
            process = subprocess.Popen(
                command, stdout=subprocess.PIPE, stderr=stderr, text=True, env=env,
                start_new_session=True,
            )  # fmt: skip
        run = _Running(job.id, process, Path(handle.name), stderr_path)
        run.reader = threading.Thread(target=self._read, args=(run,), daemon=True)
        run.reader.start()
        with self._lock:
            self.running[job.id] = run
        log.info("job %s: driver started (pid %d)", job.id, process.pid)

    def _read(self, run: _Running) -> None:
        assert run.process.stdout is not None
        for line in run.process.stdout:
            try:
                event = json.loads(line)
            except json.JSONDecodeError:
                continue
            if event.get("event") == "progress" and event.get("status") == "running":
                self.repository.set_progress(run.job_id, event["stage"], 100 * event["fraction"])
            elif event.get("event") == "result":
                run.result = event

    def _settle(self, run: _Running) -> None:
        if run.reader:
            run.reader.join(timeout=5)
        with self._lock:
            self.running.pop(run.job_id, None)
        run.config_path.unlink(missing_ok=True)
        result = run.result
        code = run.process.returncode
        if result is None and not run.cancelled:
            _end_group(run.process.pid)  # its local Ray, if it left one
        if run.cancelled:
            self.repository.finish(run.job_id, "cancelled", error="cancelled on request")
        elif result is None and code < 0 and self._rerun_killed(run.job_id, -code):
            return
        elif result is None:
            why = _last_line(run.stderr_path)
            self.repository.finish(
                run.job_id,
                "failed",
                error=_exit_description(code)
                + (f": {why}" if why else "")
                + f" (its stderr: {run.stderr_path})",
            )
        elif result["status"] == "succeeded":
            self.repository.finish(run.job_id, "succeeded")
        elif result["status"] == "incomplete":
            missing = ", ".join(result["not_built"])
            self.repository.finish(
                run.job_id,
                "failed",
                error=f"this method's stages are not built yet: {missing}",
                error_stage=result["not_built"][0] if result["not_built"] else None,
            )
        else:
            self.repository.finish(
                run.job_id, "failed", error=result["error"], error_stage=result["failed_stage"]
            )
        log.info("job %s: driver ended", run.job_id)
        if self.on_finished:
            self.on_finished(run.job_id)

    def _rerun_killed(self, job_id: str, signum: int) -> bool:
        """Requeue a job whose driver a signal killed, if it has runs left; whether it did."""
        job = self.repository.job(job_id)
        if job is None or job.attempts >= self.settings.driver_runs:
            return False
        if not self.repository.requeue(job_id):
            return False
        log.warning(
            "job %s: its driver was killed (%s); requeued for run %d of %d, which resumes "
            "from the last complete stage",
            job_id, _signal_name(signum), job.attempts + 1, self.settings.driver_runs,
        )  # fmt: skip
        return True

    def wait_idle(self, timeout_s: float) -> bool:
        """Whether every running job ended within `timeout_s` (tests, shutdown)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if not self.running:
                return True
            time.sleep(0.1)
        return not self.running


def _terminate(process: subprocess.Popen) -> None:
    """SIGTERM to the driver's process group, SIGKILL if it has not gone in KILL_AFTER_S."""
    if process.poll() is not None:
        return
    try:
        os.killpg(process.pid, 15)
        process.wait(timeout=KILL_AFTER_S)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, 9)
    except ProcessLookupError:
        pass


def _end_group(pgid: int) -> None:
    """SIGKILL whatever is left in a dead driver's process group (it led one)."""
    try:
        os.killpg(pgid, signal.SIGKILL)
    except (ProcessLookupError, PermissionError):
        pass


def _signal_name(signum: int) -> str:
    try:
        return signal.Signals(signum).name
    except ValueError:
        return f"signal {signum}"


def _exit_description(code: int) -> str:
    if code < 0:
        return f"the job's driver was killed by {_signal_name(-code)} (every run allowed)"
    return f"the job's driver exited with status {code}"


def _last_line(path: Path, limit: int = 300) -> str:
    """The last non-blank line of a file (a traceback's exception), at most `limit` chars."""
    try:
        with path.open("rb") as file:
            file.seek(max(0, path.stat().st_size - 8192))
            lines = file.read().decode("utf-8", "replace").splitlines()
    except OSError:
        return ""
    last = next((line.strip() for line in reversed(lines) if line.strip()), "")
    return last[:limit]

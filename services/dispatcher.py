"""The dispatcher: queued jobs to drivers, at most `max_concurrent_jobs` at once.

Each claimed job gets a driver, `python -m workers.job_process` (the API process never loads
JAX or runs a stage), whose JSON lines update the job's stage, percent and heartbeat in the
database (services/job_drivers.py):
- embedded (and with `KILN_RAY_ADDRESS`): a child process of this one (`LocalDriver`);
- cluster mode (`KILN_RAY_JOBS_ADDRESS`): a Ray job on the cluster (`ClusterDriver`), recorded
  as the job's `driver_id`. It outlives this process: stopping the dispatcher releases its jobs
  (`JobRepository.release`) and the next dispatcher to start, here or in another replica,
  follows them again (`JobRepository.adopt`; also those of a dispatcher silent for
  `heartbeat_timeout_s`).

Claiming is an atomic state change in the database (`JobRepository.claim_next`), so two API
replicas never start one job. A local driver that stops heartbeating for `heartbeat_timeout_s`
(its host died) is requeued and resumes: the driver skips the stages that completed. A driver
ended from outside before it reported a result (a signal: out of memory, a killed process; on
the cluster also the loss of its node) is requeued the same way, until the job has had
`driver_runs` drivers. A driver that exits with a status of its own is a bug, reported as the
job's failure. Cancelling stops the driver (SIGTERM: its Ray tasks are cancelled with it; after
a few seconds SIGKILL).
"""

from __future__ import annotations

import logging
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pipeline.config import resolve
from services.job_database import JobRecord, JobRepository
from services.job_drivers import ClusterDriver, Ended, LocalDriver, jobs_client
from services.settings import Settings

log = logging.getLogger("kiln.dispatcher")
POLL_S = 0.5
# After the cluster's Jobs API failed to take a job, claim nothing for this long.
CLUSTER_RETRY_S = 10.0


@dataclass
class _Running:
    job_id: str
    driver: LocalDriver | ClusterDriver
    cancelled: bool = False
    unreachable_since: float | None = None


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
        self._client: Any = None  # the Ray Jobs API client, in cluster mode
        self._cluster_down_until = 0.0

    @property
    def cluster_mode(self) -> bool:
        return self.settings.ray_jobs_address is not None

    # --- lifecycle ------------------------------------------------------------------------

    def start(self) -> None:
        if self.cluster_mode and self.settings.store.startswith("file:"):
            log.warning(
                "cluster mode with a directory store (%s): every Ray node must see that "
                "folder at the same path (a shared filesystem); otherwise set KILN_STORE_URL "
                "to an s3:// store",
                self.settings.store,
            )
        self._thread = threading.Thread(target=self._loop, name="kiln-dispatcher", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop claiming. Local drivers are ended (their jobs go back to the queue and resume
        when a dispatcher next runs); cluster drivers run on, released to the next one."""
        self._stop.set()
        if self._thread:
            self._thread.join(timeout=10)
        with self._lock:
            running = list(self.running.values())
            self.running.clear()
        for run in running:
            if run.driver.detach():
                self.repository.release(run.job_id)
                log.info("job %s: its driver %s runs on, released", run.job_id, run.driver.id)
            else:
                self.repository.requeue(run.job_id)

    def cancel(self, job_id: str) -> None:
        """End the job's driver if this dispatcher runs it (the caller marked it cancelled)."""
        with self._lock:
            run = self.running.get(job_id)
        if run is not None:
            self._stop_driver(run)

    def _stop_driver(self, run: _Running) -> None:
        run.cancelled = True
        try:
            run.driver.stop()
        except Exception as error:  # noqa: BLE001  (the cluster did not answer: the next tick retries)
            run.cancelled = False
            log.warning("job %s: stopping its driver failed: %s", run.job_id, error)

    # --- the loop ---------------------------------------------------------------------------

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._tick()
            except Exception:  # noqa: BLE001  (the loop must outlive one bad tick)
                log.exception("dispatcher tick failed")
            self._stop.wait(POLL_S)

    def _tick(self) -> None:
        timeout = self.settings.heartbeat_timeout_s
        for job_id in self.repository.requeue_stale(timeout, self.cluster_mode):
            log.warning("job %s lost its driver's heartbeat: requeued", job_id)
        if self.cluster_mode and time.monotonic() >= self._cluster_down_until:
            for job in self.repository.adopt(self.worker_id, timeout):
                self._follow(job)
        with self._lock:
            running = list(self.running.values())
        for run in running:
            ended = self._poll(run)
            if ended is None:
                self.repository.heartbeat(run.job_id)
                if not run.cancelled and self.repository.cancel_requested(run.job_id):
                    self._stop_driver(run)
            else:
                self._settle(run, ended)
        while len(self.running) < self.settings.max_concurrent_jobs:
            if self.cluster_mode and time.monotonic() < self._cluster_down_until:
                break
            job = self.repository.claim_next(self.worker_id)
            if job is None:
                break
            if not self._launch(job):
                break
            if self.on_claimed:
                self.on_claimed(job)

    def _poll(self, run: _Running) -> Ended | None:
        """How the driver ended, None while it runs. A cluster that does not answer for
        `heartbeat_timeout_s` counts as the driver's loss (the job is requeued)."""
        try:
            ended = run.driver.poll()
        except Exception as error:  # noqa: BLE001  (the Jobs API did not answer)
            now = time.monotonic()
            run.unreachable_since = run.unreachable_since or now
            silent = now - run.unreachable_since
            if silent < self.settings.heartbeat_timeout_s:
                log.warning("job %s: its cluster driver did not answer: %s", run.job_id, error)
                return None
            return Ended(
                None,
                killed="the loss of its cluster",
                why=f"was lost: its cluster did not answer for {silent:.0f} s ({error})",
            )
        run.unreachable_since = None
        return ended

    def _command(self, job: JobRecord) -> list[str]:
        """The driver's command line. The config travels inline (a few kB), since a driver on
        the cluster sees no file of this machine's."""
        config = resolve(job.preset, method=job.method, assignments=list(job.overrides))
        python = self.settings.ray_jobs_python if self.cluster_mode else sys.executable
        argv = [python, "-m", "workers.job_process", "--store", self.settings.store]
        argv += ["--job", job.id, "--config-json", config.model_dump_json()]
        return argv + (["--from-stage", job.restart_from] if job.restart_from else [])

    def _launch(self, job: JobRecord) -> bool:
        """Start the claimed job's driver; False (and the job requeued) if the cluster did not
        take it."""
        argv = self._command(job)
        events = self._events(job.id)
        if self.cluster_mode:
            submission_id = f"kiln-{job.id}-{job.attempts}"
            try:
                driver: LocalDriver | ClusterDriver = ClusterDriver.submit(
                    self._jobs_client(), submission_id, argv, events, job.id
                )
            except Exception as error:  # noqa: BLE001  (the cluster is down or refused it)
                log.warning("job %s: the cluster did not take its driver (%s); requeued, "
                            "next try in %.0f s", job.id, error, CLUSTER_RETRY_S)  # fmt: skip
                self.repository.requeue(job.id)
                self._cluster_down_until = time.monotonic() + CLUSTER_RETRY_S
                return False
            self.repository.set_driver(job.id, submission_id)
        else:
            env = dict(os.environ)
            if self.settings.ray_address:
                env["RAY_ADDRESS"] = self.settings.ray_address
            stderr_path = self.settings.data_dir / "drivers" / f"{job.id}.stderr"
            driver = LocalDriver(argv, env, stderr_path, events)
        with self._lock:
            self.running[job.id] = _Running(job.id, driver)
        log.info("job %s: driver started (%s)", job.id, driver.id)
        return True

    def _follow(self, job: JobRecord) -> None:
        """Follow a cluster driver another dispatcher started (`adopt` gave it to this one)."""
        try:
            driver = ClusterDriver.attach(self._jobs_client(), job.driver_id, self._events(job.id))
        except Exception as error:  # noqa: BLE001
            log.warning("job %s: cannot reach its cluster driver yet: %s", job.id, error)
            self.repository.release(job.id)
            self._cluster_down_until = time.monotonic() + CLUSTER_RETRY_S
            return
        with self._lock:
            self.running[job.id] = _Running(job.id, driver)
        log.info("job %s: following its driver %s", job.id, driver.id)

    def _jobs_client(self) -> Any:
        if self._client is None:
            self._client = jobs_client(self.settings.ray_jobs_address)
        return self._client

    def _events(self, job_id: str) -> Callable[[dict], None]:
        def on_event(event: dict) -> None:
            if event.get("event") == "progress" and event.get("status") == "running":
                self.repository.set_progress(job_id, event["stage"], 100 * event["fraction"])

        return on_event

    def _settle(self, run: _Running, ended: Ended) -> None:
        with self._lock:
            self.running.pop(run.job_id, None)
        result = ended.result
        if run.cancelled:
            self.repository.finish(run.job_id, "cancelled", error="cancelled on request")
        elif result is None and ended.killed and self._rerun_killed(run.job_id, ended):
            return
        elif result is None:
            allowed = " (every run allowed)" if ended.killed else ""
            error = f"the job's driver {ended.why}{allowed}"
            self.repository.finish(run.job_id, "failed", error=error)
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

    def _rerun_killed(self, job_id: str, ended: Ended) -> bool:
        """Requeue a job whose driver was ended from outside, if it has runs left; whether it
        did."""
        job = self.repository.job(job_id)
        if job is None or job.attempts >= self.settings.driver_runs:
            return False
        if not self.repository.requeue(job_id):
            return False
        log.warning(
            "job %s: its driver %s; requeued for run %d of %d, which resumes from the last "
            "complete stage",
            job_id, ended.why, job.attempts + 1, self.settings.driver_runs,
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

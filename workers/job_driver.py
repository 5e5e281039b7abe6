"""The job driver: a method's stage graph run on Ray, one task per stage.

`run_job(store_url, job_id, config, on_progress)` walks the method's graph
(workers/stage_graph.py): a stage whose `done.json` shows it complete for the same config,
stage version and upstream outputs is `cached`; a built stage whose needs are met runs as a Ray
task (`stage_task`, workers/stage_task.py) with the resources it declares; a stage that is not
built yet, and every stage after one, is listed and not run. The job stops at the first failing
stage. At the end the driver writes under `jobs/<job_id>/report/`: `timings.json`
(workers/stage_timings.py), `log.txt` (the job's log: every progress message and decision, with
the seconds since the run's start; each run appends to it) and `config.json`.

Tasks send progress to a `ProgressLog` actor, at most twice a second per stage; the driver
drains it while it waits and hands each message to `on_progress`. Retries: Ray retries a task
whose worker died (`max_retries`) and one that raised `TransientError` (`retry_exceptions`);
an `InputError` (the user's to fix) or any other error fails the job at once, naming the stage.

Ray: an already connected Ray is used as it is; otherwise `ray.init()` joins the cluster at
`RAY_ADDRESS` if set, else starts a local Ray of its own (never one a `ray start` left running
on this machine: `RAY_ADDRESS=auto` joins that), and shuts it down at the end.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from typing import Any

import ray

from pipeline.config import ReconstructionConfig
from pipeline.errors import ArtifactNotFound, InputError, TransientError
from workers import huge_pages, stage_manifest, stage_timings
from workers.artifact_store import open_store
from workers.stage_graph import PRODUCTS, method_stages
from workers.stage_manifest import job_key
from workers.stage_task import MAX_RETRIES, ProgressLog, stage_task
from workers.stages.base import Stage
from workers.stages.ingest import upload_source

__all__ = ["JobResult", "ProgressEvent", "run_job", "stage_task", "upload_source"]

_POLL_S = 0.25


@dataclass(frozen=True)
class ProgressEvent:
    """One message for the caller: `status` is "running" while a stage runs, then its row
    status ("ran", "cached", "failed", "not run", "blocked", "not built")."""

    stage: str
    status: str
    fraction: float
    message: str = ""


@dataclass(frozen=True)
class JobResult:
    """How a job ended.

    status: "succeeded" (every stage of the method ran or was cached), "incomplete" (every
        built stage did; `not_built` lists the rest), or "failed" (`failed_stage`, `error`).
    error_kind: "input" (the user's to fix), "transient" (retries ran out), or "internal".
    """

    job_id: str
    status: str
    timings: dict[str, Any]
    figures: dict[str, dict[str, Any]]
    not_built: tuple[str, ...] = ()
    not_produced: tuple[str, ...] = ()
    failed_stage: str | None = None
    error: str | None = None
    error_kind: str | None = None


def connect_ray() -> bool:
    """Connect to Ray unless already connected; True if this call connected (see module doc)."""
    if ray.is_initialized():
        return False
    # Every worker of the job, on any node, turns on that node's compilation cache and starts
    # with malloc on huge pages (workers/huge_pages.py).
    runtime_env = {
        "worker_process_setup_hook": "workers.compile_cache.enable",
        "env_vars": huge_pages.variables(),
    }
    if os.environ.get("RAY_ADDRESS"):
        ray.init(log_to_driver=False, runtime_env=runtime_env)
    else:
        # "local": a Ray of its own, never a cluster some `ray start` left on this machine
        # (which a bare ray.init() would join; set RAY_ADDRESS=auto for that).
        ray.init(
            address="local", include_dashboard=False, log_to_driver=False, runtime_env=runtime_env
        )
    return True


def run_job(
    store_url: str,
    job_id: str,
    config: ReconstructionConfig,
    on_progress: Callable[[ProgressEvent], None] | None = None,
    *,
    stages: Sequence[Stage] | None = None,
) -> JobResult:
    """Run the job's stages (default: `config.method`'s graph) and write its report.

    The job's upload (`upload_source`) must be in the store. Interrupting (Ctrl-C) cancels the
    job's running tasks.
    """
    graph = tuple(stages) if stages is not None else method_stages(config.method)
    connected = connect_ray()
    try:
        return _JobRun(store_url, job_id, config, graph, on_progress).run()
    finally:
        if connected:
            ray.shutdown()


def discard_from(store_url: str, job_id: str, config: ReconstructionConfig, name: str) -> list[str]:
    """Make stage `name` and every stage after it in the method's graph incomplete (their
    manifests and outputs removed), so the next run re-runs them; returns their names."""
    graph = method_stages(config.method)
    names = [s.name for s in graph]
    if name not in names:
        raise InputError(f"no stage {name!r} in {config.method}; stages: {', '.join(names)}")
    store = open_store(store_url)
    later = graph[names.index(name) :]
    for stage in later:
        stage_manifest.clear_stage(store, job_id, stage.folder)
    return [s.name for s in later]


@dataclass
class _JobRun:
    store_url: str
    job_id: str
    config: ReconstructionConfig
    stages: tuple[Stage, ...]
    on_progress: Callable[[ProgressEvent], None] | None
    status: dict[str, str] = field(default_factory=dict)
    manifests: dict[str, dict[str, Any]] = field(default_factory=dict)
    notes: dict[str, str] = field(default_factory=dict)
    log_lines: list[str] = field(default_factory=list)
    failure: tuple[str, str, str] | None = None  # stage, kind, message

    def run(self) -> JobResult:
        self.store = open_store(self.store_url)
        self.start = time.time()
        self.log_lines = self.earlier_log()
        self.log("job", f"started {datetime.now(UTC).isoformat(timespec='seconds')} on Ray")
        self.store.put_json(self.report_key("config.json"), self.config.model_dump(mode="json"))
        self.progress_log = ProgressLog.remote()
        self.node_cpus, self.has_gpus = _cluster_shape()
        pending: dict[ray.ObjectRef, Stage] = {}
        try:
            self.read_external_needs()
            while True:
                self.decide_ready(pending)
                if not pending:
                    break
                ready, _ = ray.wait(list(pending), num_returns=1, timeout=_POLL_S)
                self.drain()
                for ref in ready:
                    self.finish(pending.pop(ref), ref)
                if self.failure:
                    self.cancel(pending)
                    pending.clear()
            self.drain()  # messages that arrived after their stage's result
        except KeyboardInterrupt:
            self.cancel(pending)
            self.log("job", "cancelled")
            self.write_log()
            raise
        finally:
            ray.kill(self.progress_log)
        return self.result()

    # -- deciding what each stage does --------------------------------------------------------

    def read_external_needs(self) -> None:
        names = {stage.name for stage in self.stages}
        for need in {n for stage in self.stages for n in stage.needs} - names:
            manifest = stage_manifest.read_manifest(self.store, self.job_id, need)
            if manifest is None:
                raise InputError(f"job {self.job_id!r} has no {need}: store its photos first")
            self.manifests[need], self.status[need] = manifest, "cached"

    def decide_ready(self, pending: dict[ray.ObjectRef, Stage]) -> None:
        """Decide every stage that can be decided now (one decision can free the next)."""
        while ready := [s for s in self.undecided() if not self.waits(s)]:
            for stage in ready:
                if (ref := self.decide(stage)) is not None:
                    pending[ref] = stage

    def waits(self, stage: Stage) -> bool:
        """Whether the stage must wait for a running one (unless the job has failed)."""
        return not self.failure and any(self.status[n] == "running" for n in stage.needs)

    def undecided(self) -> list[Stage]:
        """Stages not yet decided whose needs all are."""
        return [
            stage
            for stage in self.stages
            if stage.name not in self.status and all(n in self.status for n in stage.needs)
        ]

    def decide(self, stage: Stage) -> ray.ObjectRef | None:
        """Mark the stage cached / not built / blocked / not run, or submit it."""
        needs = [self.status[n] for n in stage.needs]
        if not stage.built:
            return self.settle(stage, "not built", "not built yet")
        if self.failure or any(s in ("failed", "not run") for s in needs):
            return self.settle(stage, "not run", "an earlier stage failed")
        if any(s in ("not built", "blocked") for s in needs):
            return self.settle(stage, "blocked", "needs a stage that is not built yet")
        upstream = {n: stage_manifest.outputs_digest(self.manifests[n]) for n in stage.needs}
        reason = stage_manifest.check_complete(
            self.store,
            self.job_id,
            stage.folder,
            version=stage.version,
            config_digest=stage_manifest.config_hash(self.config, stage.config_sections),
            upstream=upstream,
        )
        if reason is None:
            self.manifests[stage.name] = stage_manifest.read_manifest(
                self.store, self.job_id, stage.folder
            )
            self.notes[stage.name] = self.manifests[stage.name]["figures"].get("note", "")
            return self.settle(stage, "cached", "complete from an earlier run")
        self.status[stage.name] = "running"
        self.log(stage.name, f"running ({reason})")
        self.emit(stage.name, "running", 0.0, "queued")
        return stage_task.options(
            name=f"{self.job_id}:{stage.name}", **self.resources(stage)
        ).remote(stage, self.store.url, self.job_id, self.config, upstream, self.progress_log)

    def resources(self, stage: Stage) -> dict[str, float]:
        if stage.gang is not None and stage.gang(self.config) > 1:
            return {"num_cpus": 0, "num_gpus": 0}  # its gang's actors hold them
        cpus = self.node_cpus if stage.cpus is None else min(stage.cpus, self.node_cpus)
        return {"num_cpus": cpus, "num_gpus": 1 if stage.gpus and self.has_gpus else 0}

    def settle(self, stage: Stage, status: str, message: str) -> None:
        self.status[stage.name] = status
        self.log(stage.name, f"{status}: {message}")
        self.emit(stage.name, status, 1.0 if status == "cached" else 0.0, message)
        return None

    # -- following running stages -------------------------------------------------------------

    def finish(self, stage: Stage, ref: ray.ObjectRef) -> None:
        try:
            manifest = ray.get(ref)
        except Exception as err:  # a stage's failure is reported in the result, not raised
            kind, message, detail = _describe_failure(err)
            self.status[stage.name] = "failed"
            self.failure = (stage.name, kind, message)
            self.log(stage.name, f"failed ({kind}): {message}")
            if detail:
                self.log(stage.name, detail)
            self.emit(stage.name, "failed", 0.0, message)
        else:
            self.status[stage.name], self.manifests[stage.name] = "ran", manifest
            self.notes[stage.name] = manifest["figures"].get("note", "")
            seconds = manifest["timings"]["wall_s"]
            self.log(stage.name, f"ran in {seconds:.1f} s; figures {manifest['figures']}")
            self.emit(stage.name, "ran", 1.0, f"{seconds:.1f} s")
        self.write_log()

    def drain(self) -> None:
        for stamp, stage, fraction, message in ray.get(self.progress_log.drain.remote()):
            self.log(stage, message, stamp)
            if self.status.get(stage) == "running":  # late messages must not reopen a bar
                self.emit(stage, "running", fraction, message)

    def cancel(self, pending: dict[ray.ObjectRef, Stage]) -> None:
        for ref, stage in pending.items():
            ray.cancel(ref, force=True)
            self.status[stage.name] = "not run"
            self.log(stage.name, "cancelled")

    # -- reporting ----------------------------------------------------------------------------

    def emit(self, stage: str, status: str, fraction: float, message: str) -> None:
        if self.on_progress is not None:
            self.on_progress(ProgressEvent(stage, status, fraction, message))

    def log(self, stage: str, message: str, stamp: float | None = None) -> None:
        elapsed = (stamp or time.time()) - self.start
        self.log_lines.append(f"{elapsed:9.1f} s  {stage:<10}  {message}")

    def report_key(self, name: str) -> str:
        return job_key(self.job_id, f"report/{name}")

    def earlier_log(self) -> list[str]:
        """The log of the job's earlier runs, if any: each run appends to it."""
        try:
            return self.store.get_bytes(self.report_key("log.txt")).decode().splitlines()
        except ArtifactNotFound:
            return []

    def write_log(self) -> None:
        self.store.put_bytes(
            self.report_key("log.txt"), ("\n".join(self.log_lines) + "\n").encode()
        )

    def result(self) -> JobResult:
        rows = []
        for stage in self.stages:
            manifest = self.manifests.get(stage.name)
            status = self.status.get(stage.name, "not run")
            timings = manifest["timings"] if manifest and status in ("ran", "cached") else None
            row = stage_timings.stage_row(
                self.config.method, stage.name, status, timings, self.notes.get(stage.name, "")
            )
            row["figures"] = manifest["figures"] if timings else None
            rows.append(row)
        not_built = tuple(s.name for s in self.stages if self.status.get(s.name) == "not built")
        done = {s.name for s in self.stages if self.status.get(s.name) in ("ran", "cached")}
        job_status = "failed" if self.failure else ("incomplete" if not_built else "succeeded")
        timings = stage_timings.build_timings(
            job_id=self.job_id,
            method=self.config.method,
            preset=self.config.preset,
            status=job_status,
            run_wall_s=time.time() - self.start,
            rows=rows,
        )
        self.store.put_json(self.report_key("timings.json"), timings)
        self.log("job", f"{job_status} in {timings['run_wall_s']:.1f} s")
        self.write_log()
        stage_name, kind, message = self.failure or (None, None, None)
        return JobResult(
            job_id=self.job_id,
            status=job_status,
            timings=timings,
            figures={row["stage"]: row["figures"] for row in rows if row["figures"] is not None},
            not_built=not_built,
            not_produced=tuple(key for key, stage in PRODUCTS if stage not in done),
            failed_stage=stage_name,
            error=message,
            error_kind=kind,
        )


def _cluster_shape() -> tuple[int, bool]:
    """(CPUs of the largest alive node, whether the cluster has any GPU)."""
    nodes = [node["Resources"] for node in ray.nodes() if node.get("Alive")]
    cpus = max((int(r.get("CPU", 0)) for r in nodes), default=1)
    return max(cpus, 1), any(r.get("GPU", 0) > 0 for r in nodes)


def _describe_failure(err: BaseException) -> tuple[str, str, str]:
    """(kind, message for the user, detail for the log) of a failed stage task."""
    cause = getattr(err, "cause", None) or err
    if isinstance(cause, InputError):
        return "input", str(cause), ""
    if isinstance(cause, TransientError):
        return "transient", f"{cause} (still failing after {MAX_RETRIES} retries)", str(err)
    if isinstance(err, ray.exceptions.RayTaskError):
        return "internal", f"{type(cause).__name__}: {cause}", str(err)
    first_line = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    return "internal", f"{type(err).__name__}: {first_line}", str(err)

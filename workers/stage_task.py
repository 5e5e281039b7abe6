"""One stage as a Ray task (`stage_task`), and the actor its progress goes to (`ProgressLog`).

Each stage task runs in a fresh worker (max_calls=1): peak memory is then the stage's own, and
memory JAX or COLMAP held goes back when the stage ends. This module is what such a worker
imports to run it, so it imports little: the worker loads the one stage it runs (the `Stage`
it is handed names its module), not the whole graph with JAX and trimesh (workers/job_driver.py
imports the graph; a worker that imported it would spend ~2 s on every stage).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import ray

from pipeline.config import ReconstructionConfig
from pipeline.errors import TransientError
from workers import stage_manifest, stage_timings
from workers.artifact_store import open_store
from workers.stage_manifest import SCRATCH, job_key
from workers.stages.base import SUBTASKS, Stage

MAX_RETRIES = 3
PROGRESS_INTERVAL_S = 0.5


@ray.remote(num_cpus=0)
class ProgressLog:
    """Collects the job's progress messages and counts each stage's attempts."""

    def __init__(self):
        self._events: list[tuple[float, str, float, str]] = []
        self._attempts: dict[str, int] = {}

    def started(self, stage: str) -> int:
        """Record a new attempt at `stage`; returns its number (1 for the first)."""
        self._attempts[stage] = self._attempts.get(stage, 0) + 1
        attempt = self._attempts[stage]
        self.report(stage, 0.0, "started" if attempt == 1 else f"attempt {attempt} (retry)")
        return attempt

    def report(self, stage: str, fraction: float, message: str) -> None:
        self._events.append((time.time(), stage, fraction, message))

    def drain(self) -> list[tuple[float, str, float, str]]:
        events, self._events = self._events, []
        return events


class Throttle:
    """A progress callback that forwards at most one message per `interval_s` (and always the
    first and the last, fraction 1)."""

    def __init__(self, send: Callable[[float, str], None], interval_s: float = PROGRESS_INTERVAL_S):
        self._send, self._interval, self._last = send, interval_s, float("-inf")

    def __call__(self, fraction: float, message: str = "") -> None:
        now = time.monotonic()
        if fraction >= 1.0 or now - self._last >= self._interval:
            self._last = now
            self._send(float(fraction), message)


@ray.remote(max_retries=MAX_RETRIES, retry_exceptions=[TransientError], max_calls=1)
def stage_task(
    stage: Stage,
    store_url: str,
    job_id: str,
    config: ReconstructionConfig,
    upstream: dict[str, str],
    log: Any,
) -> dict[str, Any]:
    """Run one stage and write its `done.json`; returns the manifest."""
    attempt = ray.get(log.started.remote(stage.name))
    store = open_store(store_url)
    digest = stage_manifest.config_hash(config, stage.config_sections)
    owner = {"version": stage.version, "config_hash": digest, "upstream": upstream}
    _prepare_folder(store, job_id, stage, owner)
    progress = Throttle(lambda fraction, message: log.report.remote(stage.name, fraction, message))
    gpus = float(ray.get_runtime_context().get_assigned_resources().get("GPU", 0.0))
    with stage_timings.task_meter(gpus) as timings:
        figures = stage.run(store, job_id, config, progress)
    timings.update(tasks=1, retries=attempt - 1)
    _add_subtasks(timings, figures.pop(SUBTASKS, None))
    manifest = stage_manifest.build_manifest(
        store,
        job_id,
        stage.name,
        stage.folder,
        version=stage.version,
        config_digest=digest,
        upstream=upstream,
        figures=figures,
        timings=timings,
    )
    stage_manifest.write_manifest(store, stage.folder, manifest)
    store.delete_prefix(job_key(job_id, f"{stage.folder}/{SCRATCH}"))
    return manifest


def _add_subtasks(timings: dict[str, Any], subtasks: dict[str, Any] | None) -> None:
    """Count the Ray tasks a sharded stage fanned out in its row: tasks, their CPU-seconds
    (one CPU each, for their wall time) and the largest peak memory among their workers."""
    if not subtasks:
        return
    timings["tasks"] += subtasks["tasks"]
    timings["cpu_s"] += subtasks["cpu_s"]
    timings["peak_rss_bytes"] = max(timings["peak_rss_bytes"], subtasks["peak_rss_bytes"])


def _prepare_folder(store, job_id: str, stage: Stage, owner: dict[str, Any]) -> None:
    """Empty the stage's folder; keep its scratch state only if the same stage version, config
    and inputs made it (a checkpoint of another config must not be resumed from)."""
    stage_manifest.clear_stage(store, job_id, stage.folder)
    owner_key = job_key(job_id, f"{stage.folder}/{SCRATCH}owner.json")
    if store.exists(owner_key) and store.get_json(owner_key) == owner:
        return
    store.delete_prefix(job_key(job_id, f"{stage.folder}/{SCRATCH}"))
    store.put_json(owner_key, owner)

"""The rasteriser (pipeline/rasteriser.py) sharded by view over Ray tasks.

The mesh goes to the object store once (`ray.put`) and batches of views fan out as tasks
(bounded in flight). Building the Embree scene costs about 1 s for 1M faces, as long as
rasterising 10 views at 640x480, so a worker process keeps the scene of the last mesh it saw
(keyed by the mesh's object id) and later batches on that worker reuse it; a worker holds at
most one scene. Pooled task workers are already running, where a fresh actor per call would
spend a second or two starting its process. Each raster goes to `reduce(view_index, raster)`
in the task and only what that keeps travels back (seen face ids for culling, whole rasters for
appearance fitting). A lost worker costs a retried batch.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import ray

from pipeline.cameras import Camera
from pipeline.errors import TransientError
from pipeline.rasteriser import Raster, rasterise
from pipeline.raycast import RayCaster
from workers.task_fan_out import fan_out
from workers.task_figures import TaskFigures, stamp

Reduce = Callable[[int, Raster], Any]


def seen_faces(_: int, raster: Raster) -> np.ndarray:
    """A `reduce` for culling: the ids of the faces the view sees."""
    return raster.seen_faces()


def whole_raster(_: int, raster: Raster) -> Raster:
    """A `reduce` that keeps everything (appearance fitting needs every pixel's face)."""
    return raster


_SCENE: dict = {}  # this worker's scene: {"key": object id hex, "caster": RayCaster}


def _caster(mesh_ref) -> tuple[RayCaster, float]:
    """The Embree scene of the referenced mesh, built here unless this worker has it; the
    seconds spent building (0 when reused)."""
    key = mesh_ref.hex()
    if _SCENE.get("key") != key:
        start = time.perf_counter()
        _SCENE.clear()  # drop the old scene before building the new one
        _SCENE.update(key=key, caster=RayCaster(*ray.get(mesh_ref), threads=1))
        return _SCENE["caster"], time.perf_counter() - start
    return _SCENE["caster"], 0.0


@ray.remote(max_retries=3, retry_exceptions=[TransientError])
def _raster_task(mesh_refs: list, views, reduce: Reduce) -> dict:
    # The ref inside a list arrives as a ref (not resolved), so its id can key the cache.
    start = time.perf_counter()
    caster, build = _caster(mesh_refs[0])
    results = [(i, reduce(i, rasterise(caster, camera))) for i, camera in views]
    rays = sum(camera.width * camera.height for _, camera in views)
    return stamp(start, results=results, rays=rays, build_seconds=build)


def rasterise_on_ray(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: Sequence[Camera],
    reduce: Reduce = seen_faces,
    views_per_task: int = 2,
    max_in_flight: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[list, TaskFigures]:
    """`reduce(i, raster of camera i)` for every camera, in camera order, and the tasks'
    figures. The mesh is [V, 3] vertices and [F, 3] faces."""
    mesh_ref = ray.put((np.asarray(vertices, np.float32), np.asarray(faces, np.int32)))
    views = list(enumerate(cameras))
    batches = [views[i : i + views_per_task] for i in range(0, len(views), views_per_task)]
    results: list = [None] * len(views)
    figures = TaskFigures()

    def collect(_, result: dict) -> None:
        figures.add(result)
        for i, value in result["results"]:
            results[i] = value

    fan_out(
        batches,
        lambda batch: _raster_task.remote([mesh_ref], batch, reduce),
        collect,
        max_in_flight,
        progress,
    )
    return results, figures

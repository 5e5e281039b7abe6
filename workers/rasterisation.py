"""The rasteriser (pipeline/rasteriser.py) sharded by view over Ray tasks.

The mesh goes to the object store once (`ray.put`); each task builds the Embree scene for its
batch of views (one core: the task holds one CPU), rasterises them and hands each raster to a
`reduce(view_index, raster)` function, returning only what that keeps (a list of seen face ids
for culling, pixel statistics for a benchmark), never the rasters themselves unless asked.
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
_RETRY = {"max_retries": 3, "retry_exceptions": [TransientError]}


def seen_faces(_: int, raster: Raster) -> np.ndarray:
    """A `reduce` for culling: the ids of the faces the view sees."""
    return raster.seen_faces()


def whole_raster(_: int, raster: Raster) -> Raster:
    """A `reduce` that keeps everything (appearance fitting needs every pixel's face)."""
    return raster


@ray.remote(**_RETRY)
def _raster_task(mesh: tuple[np.ndarray, np.ndarray], views, reduce: Reduce) -> dict:
    start = time.perf_counter()
    caster = RayCaster(*mesh, threads=1)
    build = time.perf_counter() - start
    results = [(i, reduce(i, rasterise(caster, camera))) for i, camera in views]
    rays = sum(camera.width * camera.height for _, camera in views)
    return stamp(start, results=results, rays=rays, build_seconds=build)


def rasterise_on_ray(
    vertices: np.ndarray,
    faces: np.ndarray,
    cameras: Sequence[Camera],
    reduce: Reduce = seen_faces,
    views_per_task: int = 4,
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
        lambda batch: _raster_task.remote(mesh_ref, batch, reduce),
        collect,
        max_in_flight,
        progress,
    )
    return results, figures

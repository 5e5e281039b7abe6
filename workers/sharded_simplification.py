"""Quadric simplification sharded over spatial chunks as Ray tasks.

A mesh of at most `chunk_faces` faces is simplified in one call. A larger one is cut into
chunks (pipeline/quadric_simplification.split_chunks), as many as it takes to keep each under
`chunk_faces`, rounded up to a multiple of the cluster's CPUs so no worker idles at the end.
The mesh and its chunk labels go to the object store once; each task cuts out its chunk,
simplifies it with its seams held fixed and returns the small result; the driver welds the
chunks into one crack-free mesh (merge_chunks), in chunk order, so every run gives the same mesh.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np
import ray

from pipeline.errors import TransientError
from pipeline.quadric_simplification import (
    AGGRESSIVENESS,
    SimplifiedMesh,
    merge_chunks,
    simplify,
    simplify_chunk,
    split_chunks,
)
from workers.task_fan_out import fan_out
from workers.task_figures import TaskFigures, stamp

# The most faces one call takes. One call's time grows faster than its face count (measured
# on a 3.7M-face mesh: half of it took 2.5 s, a quarter 1.0 s, the whole 4.6 s), so chunks of
# about 1M faces beat one chunk per worker, at a seam band that costs ~2 % in mean distance.
CHUNK_FACES = 1_000_000
_RETRY = {"max_retries": 3, "retry_exceptions": [TransientError]}


def chunk_count(faces: int, chunk_faces: int, workers: int) -> int:
    """Chunks for a mesh of `faces` faces: 1 if one call takes it, else enough to keep each
    under `chunk_faces`, rounded up to a multiple of `workers`."""
    if faces <= chunk_faces:
        return 1
    needed = math.ceil(faces / chunk_faces)
    return workers * math.ceil(needed / workers)


@ray.remote(**_RETRY)
def _chunk_task(mesh, chunk: int, ratio: float, agg: float) -> dict:
    start = time.perf_counter()
    vertices, faces, labels = mesh
    part = simplify_chunk(vertices, faces, labels, chunk, ratio, agg)
    return stamp(start, mesh=part)


def simplify_on_ray(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_faces: int,
    chunk_faces: int = CHUNK_FACES,
    chunks: int | None = None,
    agg: float = AGGRESSIVENESS,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[SimplifiedMesh, TaskFigures]:
    """The mesh decimated to about `target_faces` faces. `chunks` forces a chunk count;
    by default `chunk_count` decides from `chunk_faces` and the cluster's CPUs."""
    figures = TaskFigures()
    workers = max(1, int(ray.cluster_resources().get("CPU", 1)))
    count = chunks or chunk_count(len(faces), chunk_faces, workers)
    if count == 1:
        start = time.perf_counter()
        mesh = simplify(vertices, faces, target_faces, agg=agg)
        figures.add(stamp(start))
        return mesh, figures
    labels = split_chunks(vertices, faces, count)
    mesh_ref = ray.put((np.asarray(vertices, np.float32), np.asarray(faces, np.int32), labels))
    ratio = target_faces / len(faces)
    parts: list[SimplifiedMesh | None] = [None] * count

    def collect(chunk: int, result: dict) -> None:
        figures.add(result)
        parts[chunk] = result["mesh"]

    fan_out(
        range(count),
        lambda chunk: _chunk_task.remote(mesh_ref, chunk, ratio, agg),
        collect,
        max_in_flight=workers,
        progress=progress,
    )
    return merge_chunks(parts), figures

"""BOG's volumetric fusion on Ray: depth maps by views, the TSDF by blocks.

- `depths_on_ray`: one task per batch of training views renders their surface depth maps from
  the opacity grid (pipeline/opacity_depth.py); the grid's parameters go to the object store
  once (`ray.put`).
- `fuse_on_ray`: the first pass (which blocks each view's band reaches) runs here; then one
  task per batch of blocks casts every view's band and free votes on its blocks
  (pipeline/volumetric_fusion.fuse_blocks), and the parts are merged. Each voxel's votes depend
  on its position only, so the merged volume is exactly the unsharded fusion's. The depth maps
  and the per-view block lists go to the object store once.
Tasks are bounded in flight (workers/task_fan_out.py) and retried on lost workers.
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable

import numpy as np
import ray

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera
from pipeline.errors import TransientError
from pipeline.opacity_depth import depth_map
from pipeline.opacity_rendering import OpacitySpecs
from pipeline.volumetric_fusion import (
    FusionParams,
    SparseTSDF,
    fuse_blocks,
    merge_volumes,
    touched_by_views,
)
from workers.task_fan_out import default_in_flight, fan_out
from workers.task_figures import TaskFigures, stamp

Progress = Callable[[int, int], None] | None
_RETRY = {"max_retries": 3, "retry_exceptions": [TransientError]}


@ray.remote(**_RETRY)
def _depth_task(params, frozen, specs, cameras, threshold, chunk) -> dict:
    start = time.perf_counter()
    depths = [depth_map(params, frozen, specs, c, threshold, chunk) for c in cameras]
    rays = sum(c.width * c.height for c in cameras)
    return stamp(start, depths=depths, points=rays)


def depths_on_ray(
    params: dict,
    frozen: dict,
    specs: OpacitySpecs,
    cameras: list[Camera],
    threshold: float,
    views_per_task: int,
    chunk: int = 8192,
    progress: Progress = None,
) -> tuple[list[np.ndarray], TaskFigures]:
    """Each camera's [H, W] float32 surface z-depth (+inf: nothing opaque), in camera order."""
    params_ref, frozen_ref = ray.put(params), ray.put(frozen)
    starts = range(0, len(cameras), views_per_task)
    depths: list = [None] * len(cameras)
    figures = TaskFigures()

    def collect(first, result):
        figures.add(result)
        depths[first : first + len(result["depths"])] = result["depths"]

    fan_out(
        starts,
        lambda first: _depth_task.remote(
            params_ref,
            frozen_ref,
            specs,
            cameras[first : first + views_per_task],
            threshold,
            chunk,
        ),
        collect,
        None,
        progress,
    )
    return depths, figures


@ray.remote(**_RETRY)
def _fusion_task(depths, cameras, grid, blocks, touched, params) -> dict:
    start = time.perf_counter()
    volume = fuse_blocks(depths, cameras, grid, blocks, touched, params)
    return stamp(start, volume=volume, points=int(volume.weight.size))


def fuse_on_ray(
    depths: list[np.ndarray],
    cameras: list[Camera],
    grid: BlockGrid,
    params: FusionParams,
    tasks_per_cpu: int = 2,
    progress: Progress = None,
) -> tuple[SparseTSDF, TaskFigures]:
    """The fused volume of all depth maps; each task fuses a contiguous run of blocks (one
    thread each: the tasks are the parallelism)."""
    blocks, touched = touched_by_views(depths, cameras, grid, params)
    if len(blocks) == 0:
        return fuse_blocks(depths, cameras, grid, blocks, touched, params), TaskFigures()
    count = min(len(blocks), tasks_per_cpu * default_in_flight())
    shards = np.array_split(np.arange(len(blocks)), count)
    depths_ref, touched_ref = ray.put(list(depths)), ray.put(touched)
    serial = dataclasses.replace(params, threads=1)
    parts: dict[int, SparseTSDF] = {}
    figures = TaskFigures()

    def collect(index, result):
        figures.add(result)
        parts[index] = result["volume"]

    fan_out(
        range(count),
        lambda index: _fusion_task.remote(
            depths_ref, cameras, grid, blocks[shards[index]], touched_ref, serial
        ),
        collect,
        None,
        progress,
    )
    return merge_volumes([parts[i] for i in range(count)]), figures

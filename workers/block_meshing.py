"""Block marching cubes of a scalar field as Ray tasks.

The driver picks the blocks the level set can reach (pipeline/block_grid.surface_blocks), puts
the field on the object store once, and fans batches of blocks out to tasks with a bounded
number in flight (ray.wait). Each task evaluates its blocks (skipping empty sub-blocks),
runs marching cubes on each and returns one small mesh; the driver welds them
(pipeline/block_marching_cubes.weld_blocks). A lost worker costs a retried task.
"""

from __future__ import annotations

import os
import resource
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import ray

from pipeline.block_grid import BlockGrid, ScalarField, evaluate_block, surface_blocks
from pipeline.block_marching_cubes import BlockMesh, march_block, weld_blocks
from pipeline.errors import TransientError
from workers.task_fan_out import fan_out


@dataclass
class MeshingStats:
    """Figures for the time table: block counts, points evaluated, task seconds, and each
    worker process's peak RSS (bytes, by pid)."""

    blocks_total: int = 0
    blocks_active: int = 0
    blocks_with_faces: int = 0
    points_evaluated: int = 0
    tasks: int = 0
    task_seconds: float = 0.0
    wall_seconds: float = 0.0
    worker_peak_rss: dict[int, int] = field(default_factory=dict)

    def as_dict(self) -> dict:
        out = {k: v for k, v in self.__dict__.items() if k != "worker_peak_rss"}
        out["worker_peak_rss_bytes"] = sum(self.worker_peak_rss.values())
        return out


def mesh_blocks(
    fn: ScalarField,
    grid: BlockGrid,
    blocks: np.ndarray,
    level: float = 0.0,
    lipschitz: float = 1.0,
    sub_cells: int = 8,
) -> dict:
    """Evaluate and mesh a batch of blocks: the body of one task (plain function).

    Returns {"mesh": BlockMesh (the blocks' meshes concatenated), "points": evaluated points,
    "with_faces": blocks that made triangles, "seconds", "pid", "peak_rss"}.
    """
    start = time.perf_counter()
    meshes, points = [], 0
    for block in blocks:
        values = evaluate_block(fn, grid, block, lipschitz, sub_cells, level)
        points += int(values.evaluated.sum())
        meshes.append(march_block(values.values, tuple(grid.block_origin(block)), level))
    return {
        "mesh": concatenate(meshes),
        "points": points,
        "with_faces": sum(1 for m in meshes if len(m.faces)),
        "seconds": time.perf_counter() - start,
        "pid": os.getpid(),
        "peak_rss": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024,
    }


def concatenate(meshes: list[BlockMesh]) -> BlockMesh:
    """Several block meshes as one (vertices not merged; weld_blocks does that)."""
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return BlockMesh.empty()
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes[:-1]])
    return BlockMesh(
        vertices=np.concatenate([m.vertices for m in meshes]),
        faces=np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=True)]).astype(
            np.int32
        ),
        edge_keys=np.concatenate([m.edge_keys for m in meshes]),
    )


_mesh_blocks_task = ray.remote(max_retries=3, retry_exceptions=[TransientError])(mesh_blocks)


def mesh_field(
    fn: ScalarField,
    grid: BlockGrid,
    level: float = 0.0,
    lipschitz: float = 1.0,
    sub_cells: int = 8,
    blocks_per_task: int = 4,
    max_in_flight: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[np.ndarray, np.ndarray, MeshingStats]:
    """The level set of `fn` on `grid` as one welded mesh, computed by Ray tasks.

    Returns vertices [n, 3] float32 in grid index units (grid.coords maps them to
    coordinates), faces [m, 3] int32, and the stats.
    """
    start = time.perf_counter()
    blocks = surface_blocks(fn, grid, lipschitz, level)
    batches = [blocks[i : i + blocks_per_task] for i in range(0, len(blocks), blocks_per_task)]
    stats = MeshingStats(blocks_total=grid.num_blocks, blocks_active=len(blocks))
    fn_ref = ray.put(fn)
    # Welded in batch order, whatever order the tasks finish in: the same mesh every run.
    meshes: list[BlockMesh | None] = [None] * len(batches)

    def collect(call, r: dict) -> None:
        # A copy, so the object store's buffer is released now rather than at the end.
        m = r["mesh"]
        meshes[call[0]] = BlockMesh(m.vertices.copy(), m.faces.copy(), m.edge_keys.copy())
        stats.points_evaluated += r["points"]
        stats.blocks_with_faces += r["with_faces"]
        stats.tasks += 1
        stats.task_seconds += r["seconds"]
        pid = r["pid"]
        stats.worker_peak_rss[pid] = max(stats.worker_peak_rss.get(pid, 0), r["peak_rss"])

    fan_out(
        enumerate(batches),
        lambda call: _mesh_blocks_task.remote(fn_ref, grid, call[1], level, lipschitz, sub_cells),
        collect,
        max_in_flight,
        progress,
    )
    vertices, faces = weld_blocks(meshes)
    stats.wall_seconds = time.perf_counter() - start
    return vertices, faces, stats

"""BakedSDF's baking on Ray: the visibility mask by views, f by blocks, marching cubes and
region growing by blocks.

- `visibility_on_ray`: one task per batch of training views renders their rays (every
  `visibility_stride`-th pixel) and returns the cells they see (pipeline/visibility_mask.py).
- `evaluate_on_ray`: one task per batch of blocks evaluates f where the surface can be
  (pipeline/block_grid.py) and writes the values to the artifact store, one `.npz` per batch;
  the index {block: key} is all the driver keeps.
- `StoreMesher`: the block mesher region growing calls (pipeline/region_growing.py): one task
  per stored batch loads its values and meshes its blocks under their cell masks.
The field's parameters go to the object store once (`ray.put`); tasks are bounded in flight.
"""

from __future__ import annotations

import io
import time
from collections.abc import Callable

import numpy as np
import ray

from pipeline.block_grid import BlockGrid, ScalarField, evaluate_block, surface_blocks
from pipeline.block_marching_cubes import BlockMesh, march_block
from pipeline.cameras import Camera
from pipeline.config import FieldConfig, MeshConfig
from pipeline.errors import TransientError
from pipeline.rays import camera_rays
from pipeline.region_growing import Block, CellMasks
from pipeline.sdf_rendering import FieldSpecs
from pipeline.visibility_mask import visible_cells
from workers.artifact_store import open_store
from workers.task_fan_out import fan_out
from workers.task_figures import TaskFigures, stamp

Progress = Callable[[int, int], None] | None
_RETRY = {"max_retries": 3, "retry_exceptions": [TransientError]}


# --- visibility ---------------------------------------------------------------------------


@ray.remote(**_RETRY)
def _visibility_task(params, specs, field_config, cameras, grid, threshold, stride) -> dict:
    start = time.perf_counter()
    rays = [camera_rays(c) for c in cameras]
    origins = np.concatenate([o[::stride, ::stride].reshape(-1, 3) for o, _ in rays])
    dirs = np.concatenate([d[::stride, ::stride].reshape(-1, 3) for _, d in rays])
    cells = visible_cells(params, specs, field_config, origins, dirs, grid, threshold)
    return stamp(start, cells=cells.astype(np.int32))


def visibility_on_ray(
    params: dict,
    specs: FieldSpecs,
    field_config: FieldConfig,
    cameras: list[Camera],
    grid: BlockGrid,
    config: MeshConfig,
    views_per_task: int = 4,
    progress: Progress = None,
) -> tuple[np.ndarray, TaskFigures]:
    """The cells the training views see, [k, 3] int64 unique."""
    params_ref = ray.put(params)
    batches = [cameras[i : i + views_per_task] for i in range(0, len(cameras), views_per_task)]
    figures, found = TaskFigures(), []

    def collect(_, result):
        figures.add(result)
        found.append(result["cells"])

    fan_out(
        batches,
        lambda batch: _visibility_task.remote(
            params_ref,
            specs,
            field_config,
            batch,
            grid,
            config.visibility_threshold,
            config.visibility_stride,
        ),
        collect,
        None,
        progress,
    )
    cells = np.unique(np.concatenate(found), axis=0) if found else np.zeros((0, 3), np.int32)
    return cells.astype(np.int64), figures


# --- values -------------------------------------------------------------------------------


def block_name(block) -> str:
    """A block's name in the stored values: `b_<i>_<j>_<k>`."""
    return "b_{}_{}_{}".format(*(int(b) for b in block))


def parse_block_name(name: str) -> Block:
    return tuple(int(x) for x in name.removeprefix("b_").split("_"))


@ray.remote(**_RETRY)
def _evaluate_task(fn, grid, blocks, config: MeshConfig, store_url: str, key: str) -> dict:
    start = time.perf_counter()
    arrays, points = {}, 0
    for block in blocks:
        values = evaluate_block(
            fn, grid, block, config.lipschitz, config.sub_cells, config.iso_level
        )
        arrays[block_name(block)] = values.values
        points += int(values.evaluated.sum())
    open_store(store_url).put_arrays(key, **arrays)
    return stamp(start, key=key, blocks=[tuple(int(b) for b in x) for x in blocks], points=points)


def evaluate_on_ray(
    fn: ScalarField,
    grid: BlockGrid,
    config: MeshConfig,
    store_url: str,
    prefix: str,
    blocks_per_task: int = 4,
    progress: Progress = None,
) -> tuple[dict[Block, str], TaskFigures]:
    """Evaluate f on every block the level set may reach; the values go to
    `<prefix>batch_<n>.npz`. Returns {block: key} and the figures."""
    blocks = surface_blocks(fn, grid, config.lipschitz, config.iso_level)
    batches = [blocks[i : i + blocks_per_task] for i in range(0, len(blocks), blocks_per_task)]
    fn_ref = ray.put(fn)
    index: dict[Block, str] = {}
    figures = TaskFigures()

    def collect(_, result):
        figures.add(result)
        index.update({tuple(b): result["key"] for b in result["blocks"]})

    fan_out(
        enumerate(batches),
        lambda item: _evaluate_task.remote(
            fn_ref, grid, item[1], config, store_url, f"{prefix}batch_{item[0]:06d}.npz"
        ),
        collect,
        None,
        progress,
    )
    return index, figures


# --- meshing ------------------------------------------------------------------------------


@ray.remote(**_RETRY)
def _mesh_task(grid, store_url: str, key: str, masks: dict, level: float) -> dict:
    start = time.perf_counter()
    # np.load reads an .npz lazily: only the blocks being re-meshed are decoded.
    with np.load(io.BytesIO(open_store(store_url).get_bytes(key))) as stored:
        meshes = {
            block: march_block(
                stored[block_name(block)], tuple(grid.block_origin(block)), level, cells=mask
            )
            for block, mask in masks.items()
        }
    return stamp(start, meshes=meshes)


class StoreMesher:
    """Meshes blocks from stored values under cell masks, one Ray task per stored batch
    (the `BlockMesher` of pipeline/region_growing.py). Blocks with no stored values have no
    surface (the grid stage evaluated every block the surface can reach) and are skipped."""

    def __init__(self, grid: BlockGrid, store_url: str, index: dict[Block, str], level: float):
        self.grid, self.store_url, self.index, self.level = grid, store_url, index, level
        self.figures = TaskFigures()

    def __call__(self, masks: CellMasks) -> dict[Block, BlockMesh]:
        by_key: dict[str, dict] = {}
        for block, mask in masks.items():
            if block in self.index:
                by_key.setdefault(self.index[block], {})[block] = mask
        out: dict[Block, BlockMesh] = {}

        def collect(_, result):
            self.figures.add(result)
            out.update(result["meshes"])

        fan_out(
            by_key.items(),
            lambda item: _mesh_task.remote(self.grid, self.store_url, item[0], item[1], self.level),
            collect,
            None,
            None,
        )
        return out

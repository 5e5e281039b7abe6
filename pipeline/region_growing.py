"""BakedSDF's region growing: holes in the visibility mask closed by growing it along the mesh.

Terms: a *cell mask* says which cells of a block marching cubes may mesh, [c0, c1, c2] bool
with c = the block's points per axis - 1; `CellMasks` maps block index -> its mask (blocks
with no active cell are absent). Cell c is named by its lowest corner point.

The visibility mask (visibility_mask.py) keeps the cells some training ray saw, which leaves
holes where rays were sparse. Each iteration activates the 8^3 grid-point neighbourhood of every
vertex made in the last iteration (the cells spanned by points floor(v) - 3 .. floor(v) + 4,
i.e. cells floor(v) - 3 .. floor(v) + 3), and re-meshes only the blocks whose mask grew. A hole
is closed from its rim inwards, 3 cells per iteration; the paper runs 32 iterations.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.ndimage import maximum_filter1d

from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import BlockMesh

Block = tuple[int, int, int]
CellMasks = dict[Block, np.ndarray]
# Meshes the given blocks under the given masks; may skip blocks it has no values for.
BlockMesher = Callable[[CellMasks], dict[Block, BlockMesh]]

REACH = 3  # cells each side of a vertex's cell: the 8^3 point neighbourhood


def cell_shape(grid: BlockGrid, block) -> tuple[int, int, int]:
    return tuple(n - 1 for n in grid.block_shape(block))


def cells_to_masks(cells: np.ndarray, grid: BlockGrid) -> CellMasks:
    """Global cell indices [n, 3] int (inside the grid) as per-block cell masks."""
    cells = np.asarray(cells, np.int64).reshape(-1, 3)
    blocks = cells // grid.block_cells
    masks: CellMasks = {}
    if not len(cells):
        return masks
    order = np.lexsort(blocks.T[::-1])
    blocks, cells = blocks[order], cells[order]
    starts = np.flatnonzero(np.any(np.diff(blocks, axis=0), axis=1)) + 1
    for begin, end in zip(np.r_[0, starts], np.r_[starts, len(cells)], strict=True):
        block = tuple(int(b) for b in blocks[begin])
        local = cells[begin:end] - np.asarray(block) * grid.block_cells
        mask = np.zeros(cell_shape(grid, block), bool)
        mask[local[:, 0], local[:, 1], local[:, 2]] = True
        masks[block] = mask
    return masks


def vertex_cells(vertices: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """The cell each vertex [n, 3] (grid units) lies in, [k, 3] int64, unique."""
    cells = np.clip(np.floor(vertices).astype(np.int64), 0, grid.resolution - 2)
    return np.unique(cells, axis=0)


def dilate(masks: CellMasks, grid: BlockGrid, reach: int = REACH) -> CellMasks:
    """Every cell within `reach` cells (per axis, a box) of an active cell; spills into the
    neighbouring blocks. reach < block_cells."""
    out: CellMasks = {}
    b = grid.block_cells
    for block, mask in masks.items():
        padded = np.zeros(tuple(s + 2 * reach for s in mask.shape), bool)
        padded[reach:-reach, reach:-reach, reach:-reach] = mask
        for axis in range(3):
            padded = maximum_filter1d(padded, 2 * reach + 1, axis=axis, mode="constant")
        lo = np.asarray(block) * b - reach  # global cell index of padded[0, 0, 0]
        for offset in np.ndindex(3, 3, 3):
            other = tuple(int(x) for x in np.asarray(block) + np.asarray(offset) - 1)
            if min(other) < 0 or max(other) >= grid.blocks_per_axis:
                continue
            shape = cell_shape(grid, other)
            start = np.asarray(other) * b - lo
            src = tuple(
                slice(max(s, 0), min(s + n, p))
                for s, n, p in zip(start, shape, padded.shape, strict=True)
            )
            piece = padded[src]
            if not piece.any():
                continue
            dst = tuple(slice(sl.start - s, sl.stop - s) for sl, s in zip(src, start, strict=True))
            target = out.setdefault(other, np.zeros(shape, bool))
            target[dst] |= piece
    return out


@dataclass
class GrowthStats:
    iterations: int = 0
    cells_initial: int = 0
    cells_final: int = 0
    blocks_remeshed: int = 0
    cells_per_iteration: list[int] = field(default_factory=list)


def grow_regions(
    masks: CellMasks,
    mesher: BlockMesher,
    grid: BlockGrid,
    iterations: int = 32,
    reach: int = REACH,
    progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[Block, BlockMesh], CellMasks, GrowthStats]:
    """Mesh the masked cells, then grow the masks around new vertices `iterations` times (or
    until nothing grows). Returns the final per-block meshes, the grown masks and the stats."""
    masks = {b: m.copy() for b, m in masks.items()}
    stats = GrowthStats(cells_initial=_count(masks))
    meshes = mesher(masks)
    stats.blocks_remeshed += len(masks)
    fresh = _vertices(meshes.values())
    for step in range(iterations):
        grown = dilate(cells_to_masks(vertex_cells(fresh, grid), grid), grid, reach)
        added: CellMasks = {}
        for block, mask in grown.items():
            old = masks.get(block)
            new = mask if old is None else mask & ~old
            if new.any():
                added[block] = new
                masks[block] = mask if old is None else old | mask
        if progress is not None:
            progress(step + 1, iterations)
        if not added:
            break
        stats.iterations = step + 1
        stats.cells_per_iteration.append(_count(added))
        remeshed = mesher({b: masks[b] for b in added})
        stats.blocks_remeshed += len(added)
        meshes.update(remeshed)
        fresh = _vertices_in(remeshed, added, grid)
    stats.cells_final = _count(masks)
    return meshes, masks, stats


def _count(masks: CellMasks) -> int:
    return int(sum(int(m.sum()) for m in masks.values()))


def _vertices(meshes) -> np.ndarray:
    parts = [m.vertices for m in meshes if len(m.vertices)]
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)


def _vertices_in(meshes: dict[Block, BlockMesh], added: CellMasks, grid: BlockGrid) -> np.ndarray:
    """The vertices of the re-meshed blocks that lie in newly activated cells."""
    parts = []
    for block, mesh in meshes.items():
        if block not in added or not len(mesh.vertices):
            continue
        local = np.floor(mesh.vertices).astype(np.int64) - np.asarray(block) * grid.block_cells
        local = np.clip(local, 0, np.asarray(added[block].shape) - 1)
        parts.append(mesh.vertices[added[block][local[:, 0], local[:, 1], local[:, 2]]])
    return np.concatenate(parts) if parts else np.zeros((0, 3), np.float32)

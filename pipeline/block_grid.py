"""The R^3 grid of the mesh stages, cut into blocks, and its block-sparse evaluation.

Terms: the grid has `resolution` points per axis spanning [lo, hi]^3 (contracted space,
[-2, 2]^3 by default), point (i, j, k) at `lo + (i, j, k) * voxel`. A *block* holds
`block_cells` cells per axis and passes `block_cells + 1` points (fewer at the grid's far end),
so neighbouring blocks share one layer of points (block_marching_cubes.py). Blocks are named by
integer triples `b`; block b's first point is `b * block_cells`.

The dense R^3 array is never made: only blocks the surface can reach are evaluated, and inside
them only the sub-blocks it can reach. The test is a Lipschitz bound: if |grad f| <= L then a
box of half-diagonal h around c holds no zero of f when |f(c)| > L h. For an exact signed
distance L = 1; for a trained SDF, whose eikonal loss keeps |grad f| near 1, a margin (L = 2)
makes up for where it is not exact. Points of skipped sub-blocks are not evaluated: they get
f at their sub-block's centre, which has the right sign there (no zero in the box), so
marching cubes sees the same crossings as on the dense grid.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

# f: points [n, 3] float32 -> values [n] float32.
ScalarField = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class BlockGrid:
    resolution: int
    block_cells: int = 64
    lo: float = -2.0
    hi: float = 2.0

    def __post_init__(self):
        if self.resolution < 2 or self.block_cells < 1:
            raise ValueError("a grid needs >= 2 points per axis and blocks of >= 1 cell")

    @property
    def voxel(self) -> float:
        return (self.hi - self.lo) / (self.resolution - 1)

    @property
    def blocks_per_axis(self) -> int:
        return -(-(self.resolution - 1) // self.block_cells)

    @property
    def num_blocks(self) -> int:
        return self.blocks_per_axis**3

    def all_blocks(self) -> np.ndarray:
        """Every block index, [num_blocks, 3] int64."""
        n = self.blocks_per_axis
        return np.stack(np.meshgrid(*[np.arange(n)] * 3, indexing="ij"), -1).reshape(-1, 3)

    def block_origin(self, block) -> np.ndarray:
        return np.asarray(block, np.int64) * self.block_cells

    def block_shape(self, block) -> tuple[int, int, int]:
        """Points per axis of a block: block_cells + 1, fewer at the far end of the grid."""
        origin = self.block_origin(block)
        return tuple(int(min(self.block_cells, self.resolution - 1 - o) + 1) for o in origin)

    def coords(self, index: np.ndarray) -> np.ndarray:
        """Grid indices [..., 3] (int or fractional) to coordinates [..., 3] float32."""
        return (self.lo + np.asarray(index, np.float64) * self.voxel).astype(np.float32)

    def block_points(self, block) -> np.ndarray:
        """Coordinates of a block's points, [n0, n1, n2, 3] float32."""
        axes = [
            o + np.arange(n)
            for o, n in zip(self.block_origin(block), self.block_shape(block), strict=True)
        ]
        return self.coords(np.stack(np.meshgrid(*axes, indexing="ij"), -1))


def boxes_may_cross(values: np.ndarray, half_diagonal: float, lipschitz: float) -> np.ndarray:
    """Whether a box whose centre has `values` may hold a zero of an L-Lipschitz field."""
    return np.abs(values) <= lipschitz * half_diagonal


def surface_blocks(
    fn: ScalarField, grid: BlockGrid, lipschitz: float = 1.0, level: float = 0.0
) -> np.ndarray:
    """The blocks the level set of f may reach (by the Lipschitz bound at block centres).

    Returns block indices [k, 3] int64.
    """
    blocks = grid.all_blocks()
    centres = grid.coords((blocks + 0.5) * grid.block_cells)
    half = 0.5 * np.sqrt(3.0) * grid.block_cells * grid.voxel
    keep = boxes_may_cross(fn(centres) - level, half, lipschitz)
    return blocks[keep]


@dataclass(frozen=True)
class BlockValues:
    """f on one block: `values` [n0, n1, n2] float32 (exact where `evaluated`, the sub-block
    centre's value elsewhere), `evaluated` [n0, n1, n2] bool."""

    block: tuple[int, int, int]
    values: np.ndarray
    evaluated: np.ndarray


def evaluate_block(
    fn: ScalarField,
    grid: BlockGrid,
    block,
    lipschitz: float = 1.0,
    sub_cells: int = 8,
    level: float = 0.0,
) -> BlockValues:
    """f on a block's points, skipping the sub-blocks of `sub_cells` cells that the level set
    cannot reach (module docstring)."""
    shape = grid.block_shape(block)
    origin = grid.block_origin(block)
    subs = [-(-(n - 1) // sub_cells) for n in shape]
    sub_index = np.stack(np.meshgrid(*[np.arange(s) for s in subs], indexing="ij"), -1)
    centre_values = fn(grid.coords(origin + (sub_index + 0.5) * sub_cells).reshape(-1, 3))
    centre_values = centre_values.reshape(subs)
    half = 0.5 * np.sqrt(3.0) * sub_cells * grid.voxel
    keep_cells = _sub_to_cells(
        boxes_may_cross(centre_values - level, half, lipschitz), sub_cells, shape
    )
    evaluated = _cells_to_points(keep_cells)
    values = _sub_to_points(centre_values, sub_cells, shape).astype(np.float32)
    if evaluated.any():
        values[evaluated] = fn(grid.coords(np.argwhere(evaluated) + origin))
    return BlockValues(tuple(int(b) for b in block), values, evaluated)


def _sub_to_cells(per_sub: np.ndarray, sub_cells: int, shape) -> np.ndarray:
    """A per-sub-block array repeated to its cells, [n0-1, n1-1, n2-1]."""
    out = per_sub
    for axis in range(3):
        out = np.repeat(out, sub_cells, axis=axis)
    return out[: shape[0] - 1, : shape[1] - 1, : shape[2] - 1]


def _sub_to_points(per_sub: np.ndarray, sub_cells: int, shape) -> np.ndarray:
    """A per-sub-block array at each point (a shared point takes the lower sub-block)."""
    index = [
        np.minimum(np.arange(n) // sub_cells, per_sub.shape[a] - 1) for a, n in enumerate(shape)
    ]
    return per_sub[np.ix_(*index)]


def _cells_to_points(cells: np.ndarray) -> np.ndarray:
    """Points that are a corner of some True cell, [n0, n1, n2]."""
    n0, n1, n2 = cells.shape
    points = np.zeros((n0 + 1, n1 + 1, n2 + 1), bool)
    for d0 in (0, 1):
        for d1 in (0, 1):
            for d2 in (0, 1):
                points[d0 : d0 + n0, d1 : d1 + n1, d2 : d2 + n2] |= cells
    return points

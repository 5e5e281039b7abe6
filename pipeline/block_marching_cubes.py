"""Marching cubes one block at a time, and the weld that joins the blocks into one mesh.

Terms: a grid of points indexed (i, j, k); a *block* is a box of those points given as a
`values` array of shape [n0, n1, n2] whose first point has the global index `origin`.
Neighbouring blocks share their boundary layer of points (a block of B cells passes B + 1
points per axis), so every grid cell belongs to exactly one block and no face is made twice.

Each vertex marching cubes makes lies on one grid edge (between a point and its +axis
neighbour), and its position depends only on the two values at that edge's ends. A vertex on a
block's boundary face therefore comes out bit-identical from both blocks that share the face;
`edge_keys` names the edge globally, and `weld_blocks` merges vertices with equal keys. The
result equals one marching cubes of the whole grid.

Vertices are in global grid-index units (float32: finer than 1/100 voxel up to R = 65,536);
faces wind so that normals point towards increasing values (outwards for a signed distance
that is negative inside; towards free space for a TSDF).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from skimage.measure import marching_cubes


@dataclass(frozen=True)
class BlockMesh:
    """One block's triangles: `vertices` [n, 3] float32 (global grid index units), `faces`
    [m, 3] int32 into them, `edge_keys` [n] int64 (the grid edge each vertex lies on)."""

    vertices: np.ndarray
    faces: np.ndarray
    edge_keys: np.ndarray

    @staticmethod
    def empty() -> BlockMesh:
        return BlockMesh(
            np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32), np.zeros(0, np.int64)
        )


def cell_mask(valid: np.ndarray) -> np.ndarray:
    """Cells whose 8 corner points are all valid, as skimage's `mask` wants them: cell c (the
    cell whose lowest corner is point c) is computed when mask[c + (1, 1, 1)] is True (read off
    skimage 0.26; tests/pipeline/test_block_marching_cubes.py holds it to that). [n0, n1, n2]."""
    n0, n1, n2 = (n - 1 for n in valid.shape)
    cells = np.ones((n0, n1, n2), bool)
    for d0 in (0, 1):
        for d1 in (0, 1):
            for d2 in (0, 1):
                cells &= valid[d0 : d0 + n0, d1 : d1 + n1, d2 : d2 + n2]
    mask = np.zeros(valid.shape, bool)
    mask[1:, 1:, 1:] = cells
    return mask


def march_block(
    values: np.ndarray,
    origin: tuple[int, int, int],
    level: float,
    valid: np.ndarray | None = None,
    cells: np.ndarray | None = None,
) -> BlockMesh:
    """Marching cubes (Lewiner) of one block at iso-value `level`.

    values: [n0, n1, n2] grid-point values, n >= 2 on every axis.
    origin: global grid index of values[0, 0, 0].
    valid: optional [n0, n1, n2] bool; cells touching an invalid point make no triangles
      (unobserved TSDF voxels).
    cells: optional [n0-1, n1-1, n2-1] bool, the cells to mesh (the visibility mask and its
      region growing); combined with `valid` when both are given.
    """
    values = np.asarray(values, np.float32)
    # A value exactly at the level would put vertices on grid points, shared by several edges.
    values = np.where(values == level, np.nextafter(np.float32(level), np.float32(np.inf)), values)
    mask = None if valid is None else cell_mask(np.asarray(valid, bool))
    if cells is not None:
        shifted = np.zeros(values.shape, bool)
        shifted[1:, 1:, 1:] = cells
        mask = shifted if mask is None else mask & shifted
    if mask is not None and not mask.any():
        return BlockMesh.empty()
    if not (values.min() < level < values.max()):
        return BlockMesh.empty()
    try:
        verts, faces, _, _ = marching_cubes(
            values, level, gradient_direction="descent", allow_degenerate=True, mask=mask
        )
    except RuntimeError:  # skimage: "No surface found" (every crossing cell masked out)
        return BlockMesh.empty()
    return BlockMesh(
        vertices=verts + np.asarray(origin, np.float32),
        faces=np.asarray(faces, np.int32),
        edge_keys=edge_keys(verts, origin),
    )


def edge_keys(local: np.ndarray, origin: tuple[int, int, int]) -> np.ndarray:
    """A global id per vertex of the grid edge it lies on: 3 * (linear index of the edge's
    lower point) + axis. Coordinates are taken block-local, where they are exact.

    local: [n, 3] vertex positions in the block's index units. A vertex exactly on a grid
    point (float32 rounding of a crossing at an edge's very end) gets that point's axis-0 key.
    """
    lower = np.floor(local)
    frac = local - lower
    axis = np.argmax(frac, axis=1)
    point = lower.astype(np.int64) + np.asarray(origin, np.int64)
    # 2^21 points per axis covers grids to R = 2,097,151; the key fits in int64.
    linear = (point[:, 0] << 42) | (point[:, 1] << 21) | point[:, 2]
    return linear * 3 + axis


def weld_blocks(meshes: Iterable[BlockMesh]) -> tuple[np.ndarray, np.ndarray]:
    """Join block meshes into one: vertices with equal edge keys merged, faces re-indexed,
    faces that collapsed onto fewer than 3 distinct vertices dropped.

    Returns vertices [n, 3] float32 (grid index units), faces [m, 3] int32 (int64 past 2^31
    vertices).
    """
    meshes = [m for m in meshes if len(m.faces)]
    if not meshes:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32)
    keys = np.concatenate([m.edge_keys for m in meshes])
    unique_keys, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    del keys, unique_keys
    index_type = np.int32 if len(first) < 2**31 else np.int64
    inverse = inverse.astype(index_type)
    vertices = np.concatenate([m.vertices for m in meshes])[first]
    faces, offset = [], 0
    for m in meshes:
        faces.append(inverse[m.faces.astype(index_type) + offset])
        offset += len(m.vertices)
    faces = np.concatenate(faces)
    distinct = (
        (faces[:, 0] != faces[:, 1]) & (faces[:, 1] != faces[:, 2]) & (faces[:, 0] != faces[:, 2])
    )
    return vertices, faces[distinct]

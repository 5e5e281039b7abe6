"""Thin-structure recall of a field's own surface, before any meshing: the share of points on
the true thin structures that lie within `radius` voxels of an occupied voxel of an R^3 grid.

Issue 4 scores the BOG surface as "the occupied voxels" and the BakedSDF zero set "at the same
grid resolution"; one definition serves both, so the comparison is the fields' and not their
meshers'. A voxel is *occupied* when the field says so at its centre: BOG's opacity above 1/2
(pipeline/opacity_field.py), BakedSDF's f below 0 (inside its zero set; the zero set then
passes between an occupied centre and a free one). A point is *recalled* when the Euclidean
distance from it to the cube of some occupied voxel is at most `radius * h` (h = 4 / R, the
grid over contracted space [-2, 2]^3 of pipeline/voxel_traversal.py).

Points are contracted points (inside the unit ball these are the normalised scene frame).
Only the voxels near the points are evaluated: per point the (2 ceil(radius) + 3)^3 block
around its voxel holds every cube within `radius * h` of it; the blocks' voxels are evaluated
once each through `occupied`, a callable voxels [n, 3] int32 -> bool [n].
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from pipeline.voxel_traversal import voxel_size

Occupancy = Callable[[np.ndarray], np.ndarray]


def cube_distance(points: np.ndarray, voxels: np.ndarray, resolution: int) -> np.ndarray:
    """[...] the Euclidean distance from contracted points [..., 3] to the cubes of voxels
    [..., 3] (0 inside)."""
    h = voxel_size(resolution)
    lo = -2.0 + voxels * h
    gap = np.maximum(np.maximum(lo - points, points - (lo + h)), 0.0)
    return np.linalg.norm(gap, axis=-1)


def nearby_voxels(
    points: np.ndarray, resolution: int, radius: float
) -> tuple[np.ndarray, np.ndarray]:
    """For contracted points [P, 3]: (the voxels [U, 3] int32 whose cubes lie within `radius`
    voxels of some point, each once; the pairs [N, 2] of (point id, voxel id) that are that
    close)."""
    h = voxel_size(resolution)
    reach = int(np.ceil(radius)) + 1
    steps = np.arange(-reach, reach + 1)
    offsets = np.stack(np.meshgrid(steps, steps, steps, indexing="ij"), -1).reshape(-1, 3)
    base = np.floor((points + 2.0) / h).astype(np.int64)
    candidates = base[:, None, :] + offsets[None]
    inside = np.all((candidates >= 0) & (candidates < resolution), axis=-1)
    close = inside & (cube_distance(points[:, None, :], candidates, resolution) <= radius * h)
    point_id, offset_id = np.nonzero(close)
    flat = candidates[point_id, offset_id]
    keys = (flat[:, 0] * resolution + flat[:, 1]) * resolution + flat[:, 2]
    unique, voxel_id = np.unique(keys, return_inverse=True)
    voxels = np.stack(
        [
            unique // (resolution * resolution),
            unique // resolution % resolution,
            unique % resolution,
        ],
        -1,
    )
    return voxels.astype(np.int32), np.stack([point_id, voxel_id.reshape(-1)], -1)


def occupancy_recall(
    points: np.ndarray,
    occupied: Occupancy,
    resolution: int,
    radius: float = 2.0,
    chunk: int = 20_000,
) -> float:
    """The share of contracted points [P, 3] within `radius` voxels of an occupied voxel of the
    R^3 grid."""
    points = np.asarray(points, np.float64)
    if not len(points):
        raise ValueError("no points to recall")
    recalled = np.zeros(len(points), bool)
    for begin in range(0, len(points), chunk):
        piece = points[begin : begin + chunk]
        voxels, near = nearby_voxels(piece, resolution, radius)
        if not len(voxels):
            continue
        hit = np.asarray(occupied(voxels), bool)
        np.logical_or.at(recalled, begin + near[hit[near[:, 1]], 0], True)
    return float(recalled.mean())

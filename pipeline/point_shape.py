"""The starting shape of an unbounded scene's SDF field, from its sparse SfM points.

A ball is a poor start for a scene whose objects stand apart on a ground: the part of the ball
between the objects is empty space the photos must carve away, and at preview budgets they do
not (a translucent lump stays between the objects, the largest error of the sample's held-out
views). Where the poses stage found surface points, the field can instead start as the points'
neighbourhood: f0(z) = d(z) - r, d the distance in contracted space to the nearest contracted
point, r = `radius`. So the field starts as slabs and shells around the seen surfaces, free
space is free from the first step, and the photometric loss only refines.

The points' shape holds inside the unit ball, where contraction is the identity; from |z| = 0.9
to 1.1 (`BLEND`) it gives way linearly to the ball |z| - `ball_radius`, which the dome then
joins (sdf_field). Outside, contracted distances shrink the scene (a contracted `radius` is up
to several times farther in the scene) and the SfM points thin out; started from them, 39 % of
the sample's outer ground ring (2.5-2.9 units from its centre) ended farther than 3 voxels from
the truth, against 1 % from the ball (0.6 % with the blend).

f0 is sampled once on a `resolution`^3 grid over contracted [-2, 2]^3 (`distance_grid`,
numpy) and read back by trilinear interpolation (`sample_grid`, JAX, differentiable in z).
Distances are capped at `CAP` (beyond it the field's own residual decides), which also bounds
the k-d tree's search. Without points the grid holds the ball |z| - `ball_radius`.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from pipeline.contraction import contract

CAP = 0.25  # contracted units: f0 beyond this far from every point reads as CAP - radius
BLEND = (0.9, 1.1)  # |z| over which the start goes from the points' shape to the ball
_LO, _HI = -2.0, 2.0


def grid_points(resolution: int) -> np.ndarray:
    """[R, R, R, 3] float32 the grid's points (contracted coordinates), ij-indexed."""
    axis = np.linspace(_LO, _HI, resolution, dtype=np.float32)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1)


def distance_grid(
    points: np.ndarray | None, resolution: int, radius: float, ball_radius: float
) -> np.ndarray:
    """[R, R, R] float32 f0 on the grid: distance to the nearest of `points` ([P, 3],
    normalised scene coordinates) in contracted space, capped at CAP, minus `radius`; with no
    points, the ball |z| - `ball_radius`."""
    z = grid_points(resolution).reshape(-1, 3)
    if points is None or len(points) == 0:
        return (np.linalg.norm(z, axis=-1) - ball_radius).reshape((resolution,) * 3)
    ball = np.linalg.norm(z, axis=-1) - ball_radius
    tree = cKDTree(contract(np.asarray(points, np.float64), np))
    distance, _ = tree.query(z, distance_upper_bound=CAP, workers=-1)
    shape = np.minimum(distance, CAP) - radius  # distance inf where no point lies within CAP
    inner, outer = BLEND
    weight = np.clip((np.linalg.norm(z, axis=-1) - inner) / (outer - inner), 0.0, 1.0)
    return ((1.0 - weight) * shape + weight * ball).astype(np.float32).reshape((resolution,) * 3)


def sample_grid(grid: jnp.ndarray, z: jnp.ndarray) -> jnp.ndarray:
    """Trilinear interpolation of `grid` [R, R, R] at contracted points z [..., 3] (clamped to
    the grid's box)."""
    resolution = grid.shape[0]
    u = jnp.clip((z - _LO) / (_HI - _LO) * (resolution - 1), 0.0, resolution - 1.0)
    lower = jnp.clip(jnp.floor(u), 0, resolution - 2).astype(jnp.int32)
    frac = u - lower
    flat = grid.reshape(-1)
    value = 0.0
    for corner in range(8):
        offset = [(corner >> axis) & 1 for axis in range(3)]
        index = lower + jnp.asarray(offset, jnp.int32)
        linear = (index[..., 0] * resolution + index[..., 1]) * resolution + index[..., 2]
        weight = 1.0
        for axis in range(3):
            weight = weight * (frac[..., axis] if offset[axis] else 1.0 - frac[..., axis])
        value = value + weight * flat[linear]
    return value

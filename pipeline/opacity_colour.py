"""The trained opacity grid's colour at mesh surface points: BOG's counterpart of
pipeline/field_colour.py (the appearance fit's starting point and the "mesh with the field's
own appearance" row of the evaluation, BOG Table 9).

Terms: `points` [N, 3] in normalised scene coordinates on the fused surface, `dirs` [N, 3]
unit view directions (camera to point). The fused surface runs along the faces of the grid's
first opaque voxels, so a point's own voxel may be the empty one in front: the colour is the
grid's colour of the voxel half a voxel further along the view direction (in contracted
space), seen along `dirs`, as volume rendering composites that voxel.
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.contraction import contract
from pipeline.opacity_field import OpacityFieldSpec, voxel_colour, voxel_opacity
from pipeline.voxel_traversal import voxel_index, voxel_size

CHUNK = 1 << 15


@partial(jax.jit, static_argnums=1)
def _colour(params: dict, spec: OpacityFieldSpec, points, dirs):
    step = 1e-3 * dirs
    z = contract(points, xp=jnp)
    # The view direction in contracted space: the contraction's image of a short step.
    ahead = contract(points + step, xp=jnp) - z
    ahead = ahead / jnp.maximum(jnp.linalg.norm(ahead, axis=-1, keepdims=True), 1e-12)
    voxel = voxel_index(z + 0.5 * voxel_size(spec.resolution) * ahead, spec.resolution)
    _, feature = voxel_opacity(params, spec, voxel)
    return voxel_colour(params, spec, feature, dirs)


def surface_colour(
    params: dict, spec: OpacityFieldSpec, points: np.ndarray, dirs: np.ndarray
) -> np.ndarray:
    """[N, 3] the grid's colour of each surface point seen along its direction."""
    points = np.asarray(points, np.float32)
    dirs = np.asarray(dirs, np.float32)
    out = []
    for s in range(0, len(points), CHUNK):
        # Pad the last chunk to the full size: one compilation for every call.
        n = min(CHUNK, len(points) - s)
        p = np.zeros((CHUNK, 3), np.float32)
        d = np.zeros((CHUNK, 3), np.float32)
        d[:, 2] = 1.0
        p[:n], d[:n] = points[s : s + n], dirs[s : s + n]
        out.append(np.asarray(_colour(params, spec, p, d))[:n])
    return np.concatenate(out) if out else np.zeros((0, 3), np.float32)


def head_on_colour(
    params: dict, spec: OpacityFieldSpec, points: np.ndarray, normals: np.ndarray
) -> np.ndarray:
    """[N, 3] each point's colour seen straight on, along minus its (outward, unit) normal:
    the diffuse starting value for the appearance fit."""
    return surface_colour(params, spec, points, -np.asarray(normals, np.float32))

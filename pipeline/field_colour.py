"""The trained SDF field's colour at surface points: the appearance fit's starting point and
the "mesh with the field's own appearance" row of the evaluation (BOG Table 9).

Terms: `points` [N, 3] in normalised scene coordinates (on or near the baked surface), `dirs`
[N, 3] unit view directions (camera to point). The field is asked at the contracted point, with
its normal n = grad f / |grad f| there, exactly as volume rendering asks it at a sample
(pipeline/sdf_rendering.py): rgb = sigmoid(diffuse + specular).
"""

from __future__ import annotations

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.contraction import contract
from pipeline.sdf_field import colour_logits, safe_normalize, sdf_with_gradient
from pipeline.sdf_rendering import FieldSpecs

CHUNK = 1 << 15


@partial(jax.jit, static_argnums=1)
def _colour(params: dict, specs: FieldSpecs, points: jnp.ndarray, dirs: jnp.ndarray):
    z = contract(points, xp=jnp)
    _, feat, grad = sdf_with_gradient(params["field"], specs.field, z)
    normals = safe_normalize(grad)
    diffuse, specular = colour_logits(params["field"], specs.field, feat, normals, dirs)
    return jax.nn.sigmoid(diffuse + specular), normals


def surface_colour(
    params: dict, specs: FieldSpecs, points: np.ndarray, dirs: np.ndarray
) -> np.ndarray:
    """[N, 3] the field's colour of each point seen along its direction."""
    return _chunked(params, specs, points, dirs)[0]


def head_on_colour(params: dict, specs: FieldSpecs, points: np.ndarray) -> np.ndarray:
    """[N, 3] the field's colour of each point seen straight on (along minus its normal in
    contracted space): the diffuse starting value for the per-vertex appearance."""
    _, normals = _chunked(params, specs, points, np.zeros_like(points) + [0.0, 0.0, 1.0])
    return _chunked(params, specs, points, -normals)[0]


def _chunked(params, specs, points, dirs) -> tuple[np.ndarray, np.ndarray]:
    points = np.asarray(points, np.float32)
    dirs = np.asarray(dirs, np.float32)
    rgb, normals = [], []
    for s in range(0, len(points), CHUNK):
        # Pad the last chunk to the full size: one compilation for every call.
        part = slice(s, min(s + CHUNK, len(points)))
        n = part.stop - part.start
        p = np.zeros((CHUNK, 3), np.float32)
        d = np.zeros((CHUNK, 3), np.float32)
        d[:, 2] = 1.0
        p[:n], d[:n] = points[part], dirs[part]
        c, m = _colour(params, specs, p, d)
        rgb.append(np.asarray(c)[:n])
        normals.append(np.asarray(m)[:n])
    if not rgb:
        return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.float32)
    return np.concatenate(rgb), np.concatenate(normals)

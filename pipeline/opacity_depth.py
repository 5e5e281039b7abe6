"""Surface depth maps of BOG's opacity grid: what volumetric fusion fuses (methods.md, BOG 4).

With binary opacities the surface along a ray is where it enters its first opaque voxel
(BOG 2). Per pixel centre, the frozen proposal intervals and the exact voxel traversal
(opacity_rendering.proposal_intervals, voxel_traversal.traverse_intervals) list the voxels the
ray composites and where it enters each; the surface is the entry of the voxel at which the
ray's accumulated opacity `1 - prod (1 - alpha)` first passes `threshold` (1/2). On a binary
grid that is exactly its first opaque voxel; on a grid not yet binary (early or short
training, where many voxels are half transparent) it is where half the light has been
absorbed, the median depth, instead of a surface no single voxel reaches. The depth map holds
it as a z-depth (along the camera's +z axis, world units, the form
pipeline/volumetric_fusion.py takes): `t (d . forward)` for the unit ray direction d. A ray
whose accumulated opacity never passes the threshold between the grid's near and far is +inf:
free space (fusion's free vote).

Only opacities are evaluated (no colour MLP), one pixel-centre ray per pixel: the fused
surface is a property of the grid, not of the image's anti-aliasing.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.cameras import Camera
from pipeline.contraction import contract
from pipeline.opacity_field import voxel_opacity
from pipeline.opacity_rendering import OpacitySpecs, proposal_intervals
from pipeline.rays import camera_rays
from pipeline.voxel_traversal import traverse_intervals, voxel_size


def surface_distances(params: dict, frozen: dict, specs: OpacitySpecs, origins, dirs, threshold):
    """[R] the distance along each unit ray to where it enters the voxel at which its
    accumulated opacity passes `threshold`; inf where it never does."""
    t_edges = proposal_intervals(frozen, specs, origins, dirs)
    z_edges = contract(origins[:, None, :] + t_edges[..., None] * dirs[:, None, :], xp=jnp)
    traversal = traverse_intervals(
        z_edges, t_edges, specs.field.resolution, specs.voxels_per_interval
    )
    alpha, _ = voxel_opacity(params, specs.field, traversal.voxel)
    alpha = jnp.where(traversal.valid, alpha, 0.0)
    accumulated = 1.0 - jnp.cumprod(1.0 - alpha, axis=-1)  # after each segment
    opaque = traversal.valid & (accumulated > threshold)
    first = jnp.argmax(opaque, axis=-1)
    pick = first[..., None]
    t_a = jnp.take_along_axis(traversal.t_edges[..., :-1], pick, axis=-1)[..., 0]
    t_b = jnp.take_along_axis(traversal.t_edges[..., 1:], pick, axis=-1)[..., 0]
    voxel = jnp.take_along_axis(traversal.voxel, pick[..., None], axis=-2)[..., 0, :]
    entry = _voxel_entry(origins, dirs, t_a, t_b, voxel, specs.field.resolution)
    return jnp.where(jnp.any(opaque, axis=-1), entry, jnp.inf)


def _voxel_entry(origins, dirs, t_a, t_b, voxel, resolution: int):
    """[R] where the segment [t_a, t_b] of each ray enters `voxel` [R, 3]: t_a for a segment
    that lies in one voxel, further on for an interval's remainder that stands for the voxel
    at its midpoint (voxel_traversal.py). The slab test on the segment's contracted chord, its
    fraction mapped linearly to t as the traversal maps it."""
    z_a = contract(origins + t_a[:, None] * dirs, xp=jnp)
    z_b = contract(origins + t_b[:, None] * dirs, xp=jnp)
    h = voxel_size(resolution)
    low = -2.0 + voxel.astype(jnp.float32) * h
    chord = z_b - z_a
    safe = jnp.where(jnp.abs(chord) > 1e-12, chord, 1e-12)
    near = jnp.minimum((low - z_a) / safe, (low + h - z_a) / safe)
    u = jnp.clip(jnp.max(near, axis=-1), 0.0, 1.0)
    return t_a + u * (t_b - t_a)


_surface_distances = jax.jit(surface_distances, static_argnums=(2, 5))


def depth_map(
    params: dict,
    frozen: dict,
    specs: OpacitySpecs,
    camera: Camera,
    threshold: float = 0.5,
    chunk: int = 8192,
) -> np.ndarray:
    """[H, W] float32 z-depth of the camera's pixel centres' surfaces; +inf where none.

    `params` the opacity grid's parameters, `frozen` {"proposals": [...]} the frozen proposal
    levels; rays go `chunk` at a time (the last chunk padded), so every camera of every size
    reuses one compiled function per (specs, threshold, chunk)."""
    origins, dirs = camera_rays(camera)
    flat_o = np.asarray(origins.reshape(-1, 3), np.float32)
    flat_d = np.asarray(dirs.reshape(-1, 3), np.float32)
    pieces = []
    for begin in range(0, len(flat_o), chunk):
        o, d = flat_o[begin : begin + chunk], flat_d[begin : begin + chunk]
        pad = chunk - len(o)
        t = _surface_distances(
            params,
            frozen,
            specs,
            jnp.asarray(np.pad(o, ((0, pad), (0, 0)))),
            jnp.asarray(np.pad(d, ((0, pad), (0, 0)), constant_values=1.0)),
            threshold,
        )
        pieces.append(np.asarray(t)[: len(o)])
    distance = np.concatenate(pieces)
    cosine = flat_d.astype(np.float64) @ camera.forward
    depth = np.where(np.isfinite(distance), distance * cosine, np.inf)
    return depth.astype(np.float32).reshape(camera.height, camera.width)

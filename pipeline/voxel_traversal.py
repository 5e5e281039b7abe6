"""Voxel traversal of ray intervals through BOG's R^3 grid over contracted space [-2, 2]^3.

Terms: the grid has `R` voxels per axis, of edge `h = 4 / R`; voxel `(i, j, k)` covers
`[-2 + i h, -2 + (i + 1) h) x ...` and its centre is `-2 + (index + 1/2) h`. `z` are contracted
points. An *interval* is one of the bins the proposal levels hand over along a ray, given by
its contracted end points `z_a`, `z_b` and metric ends `t_a`, `t_b`; a *segment* is the part of
an interval inside one voxel.

Why this choice (issue 4 allows exact traversal in the proposal's intervals or samples at
voxel spacing): samples at a fixed spacing either skip voxels a ray only clips (spacing near h)
or composite one voxel several times (finer), and an opacity is per voxel, not per unit length,
so a doubly counted voxel is simply wrong. Here each interval's chord is cut at every voxel
face it crosses (the per-axis face crossings, merged in order: Amanatides and Woo's traversal,
with a fixed budget of `m` segments per interval so shapes are static), each segment stands
for the voxel holding its midpoint, and a voxel met again by the next segment (a voxel that an
interval boundary cuts in two, or a zero-length segment) is composited once only. Inside the
unit ball contraction is the identity and rays are straight, so this is exact whenever an
interval crosses at most `m - 1` faces, which the proposal's narrow intervals near surfaces do;
an interval that crosses more (wide intervals in empty space) has its remainder stand for the
one voxel at the remainder's midpoint. Outside the unit ball a ray is curved in contracted
space and each interval is traversed along its chord.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Traversal(NamedTuple):
    """The segments of every ray's intervals, in order along the ray (K = n m):
    t_edges [R, K+1] metric segment ends, voxel [R, K, 3] int32 indices, valid [R, K] (a
    segment of positive length in a voxel the previous segment was not in)."""

    t_edges: jax.Array
    voxel: jax.Array
    valid: jax.Array


def voxel_size(resolution: int) -> float:
    return 4.0 / resolution


def voxel_index(z, resolution: int):
    """[..., 3] int32 index of the voxel holding contracted points z [..., 3]."""
    index = jnp.floor((z + 2.0) / voxel_size(resolution)).astype(jnp.int32)
    return jnp.clip(index, 0, resolution - 1)


def voxel_centre(index, resolution: int):
    """[..., 3] contracted centre of voxels with indices [..., 3]."""
    return -2.0 + (index.astype(jnp.float32) + 0.5) * voxel_size(resolution)


def face_crossings(z_a, z_b, resolution: int, count: int):
    """[..., count] the first `count` fractions u in [0, 1] along the chord z_a -> z_b [..., 3]
    at which it crosses a voxel face, sorted; 1 where there are fewer crossings."""
    g_a = (z_a + 2.0) / voxel_size(resolution)  # grid units: faces at the integers
    step = (z_b - z_a) / voxel_size(resolution)
    k = jnp.arange(1, count + 1, dtype=jnp.float32)
    up = jnp.floor(g_a)[..., None] + k  # the next faces above, per axis [..., 3, count]
    down = jnp.ceil(g_a)[..., None] - k  # and below
    target = jnp.where(step[..., None] > 0, up, down)
    moving = step[..., None] != 0
    u = (target - g_a[..., None]) / jnp.where(moving, step[..., None], 1.0)
    u = jnp.where(moving, u, jnp.inf).reshape(*u.shape[:-2], 3 * count)
    return jnp.minimum(jnp.sort(u, axis=-1)[..., :count], 1.0)


def traverse_intervals(z_edges, t_edges, resolution: int, per_interval: int) -> Traversal:
    """Cut the intervals between consecutive edges (z_edges [R, n+1, 3] contracted, t_edges
    [R, n+1] metric) into at most `per_interval` voxel segments each (module docstring)."""
    z_a, z_b = z_edges[:, :-1], z_edges[:, 1:]
    crossings = face_crossings(z_a, z_b, resolution, per_interval - 1)
    zeros, ones = jnp.zeros_like(crossings[..., :1]), jnp.ones_like(crossings[..., :1])
    u = jnp.concatenate([zeros, crossings, ones], axis=-1)  # [R, n, m+1]
    u_mid = 0.5 * (u[..., 1:] + u[..., :-1])
    z_mid = z_a[..., None, :] + u_mid[..., None] * (z_b - z_a)[..., None, :]
    voxel = voxel_index(z_mid, resolution)
    positive = u[..., 1:] > u[..., :-1]
    t_a, t_b = t_edges[:, :-1, None], t_edges[:, 1:, None]
    t_seg = t_a + u[..., :-1] * (t_b - t_a)  # segment starts [R, n, m]
    rays, count = positive.shape[0], positive.shape[1] * positive.shape[2]
    t_flat = jnp.concatenate([t_seg.reshape(rays, count), t_edges[:, -1:]], axis=-1)
    voxel, positive = voxel.reshape(rays, count, 3), positive.reshape(rays, count)
    return Traversal(t_flat, voxel, positive & _new_voxel(voxel, positive))


def _new_voxel(voxel, positive):
    """[R, K] whether each segment's voxel differs from that of the last positive-length
    segment before it (True for the first)."""
    index = jnp.arange(voxel.shape[1])
    last = jax.lax.cummax(jnp.where(positive, index, -1), axis=1)
    before = jnp.concatenate([jnp.full_like(last[:, :1], -1), last[:, :-1]], axis=1)
    previous = jnp.take_along_axis(voxel, jnp.maximum(before, 0)[..., None], axis=1)
    return (before < 0) | jnp.any(voxel != previous, axis=-1)

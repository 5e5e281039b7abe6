"""Voxel traversal of ray intervals: against a brute-force face-crossing reference, against
dense sampling, the fixed budget per interval, and one visit per voxel."""

import jax.numpy as jnp
import numpy as np

from pipeline.voxel_traversal import (
    face_crossings,
    traverse_intervals,
    voxel_centre,
    voxel_index,
)

R = 32  # voxel edge 0.125


def straight_rays(rng, count, length=0.6, intervals=8):
    """Rays inside the unit ball (contraction is the identity there): edges in contracted and
    metric units, n random intervals each."""
    origins = rng.uniform(-0.3, 0.3, (count, 3))
    dirs = rng.normal(size=(count, 3))
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    cuts = np.sort(rng.uniform(0, length, (count, intervals - 1)), axis=-1)
    t = np.concatenate([np.zeros((count, 1)), cuts, np.full((count, 1), length)], axis=-1)
    z = origins[:, None] + t[..., None] * dirs[:, None]
    return origins, dirs, t, z


def brute_force_voxels(origin, direction, t0, t1, resolution):
    """The voxels a straight segment passes through, in order: every face crossing of every
    axis, sorted; each piece between crossings stands for the voxel of its midpoint."""
    h = 4.0 / resolution
    ts = [t0, t1]
    for axis in range(3):
        if direction[axis] == 0:
            continue
        a = origin[axis] + t0 * direction[axis]
        b = origin[axis] + t1 * direction[axis]
        for k in range(
            int(np.floor((min(a, b) + 2) / h)) + 1, int(np.floor((max(a, b) + 2) / h)) + 1
        ):
            ts.append((k * h - 2 - origin[axis]) / direction[axis])
    ts = sorted(ts)
    voxels = []
    for lo, hi in zip(ts[:-1], ts[1:], strict=True):
        if hi - lo <= 1e-9:
            continue
        v = tuple(np.floor((origin + 0.5 * (lo + hi) * direction + 2) / h).astype(int))
        if not voxels or voxels[-1] != v:
            voxels.append(v)
    return voxels


def visited(traversal, ray):
    valid = np.asarray(traversal.valid[ray])
    return [tuple(v) for v in np.asarray(traversal.voxel[ray])[valid]]


def test_traversal_matches_brute_force_face_crossings():
    rng = np.random.default_rng(0)
    origins, dirs, t, z = straight_rays(rng, 64)
    traversal = traverse_intervals(jnp.asarray(z, jnp.float32), jnp.asarray(t, jnp.float32), R, 8)
    for ray in range(64):
        expected = brute_force_voxels(origins[ray], dirs[ray], 0.0, t[ray, -1], R)
        assert visited(traversal, ray) == expected, ray


def test_traversal_matches_dense_sampling():
    rng = np.random.default_rng(1)
    origins, dirs, t, z = straight_rays(rng, 32)
    traversal = traverse_intervals(jnp.asarray(z, jnp.float32), jnp.asarray(t, jnp.float32), R, 8)
    for ray in range(32):
        dense_t = np.linspace(0.0, t[ray, -1], 200_001)[1:-1]
        points = origins[ray] + dense_t[:, None] * dirs[ray]
        index = np.floor((points + 2) / (4.0 / R)).astype(int)
        change = np.any(index[1:] != index[:-1], axis=-1)
        dense = [tuple(v) for v in np.concatenate([index[:1], index[1:][change]])]
        assert visited(traversal, ray) == dense, ray


def test_segments_partition_the_ray_and_lie_in_their_voxel():
    rng = np.random.default_rng(2)
    origins, dirs, t, z = straight_rays(rng, 16)
    traversal = traverse_intervals(jnp.asarray(z, jnp.float32), jnp.asarray(t, jnp.float32), R, 8)
    edges = np.asarray(traversal.t_edges)
    assert np.all(np.diff(edges, axis=-1) >= 0)
    np.testing.assert_allclose(edges[:, 0], 0.0, atol=1e-6)
    np.testing.assert_allclose(edges[:, -1], t[:, -1], atol=1e-6)
    # Every positive-length segment, valid or a repeat, sits inside its voxel's box.
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    points = origins[:, None] + mid[..., None] * dirs[:, None]
    centre = np.asarray(voxel_centre(traversal.voxel, R))
    long = np.diff(edges, axis=-1) > 1e-6
    assert np.all(np.abs(points - centre)[long] <= 0.5 * 4.0 / R + 1e-5)


def test_each_voxel_is_composited_once_where_intervals_split_it():
    """Many short intervals inside one voxel: one valid segment, not one per interval."""
    origin = np.array([[0.01, 0.02, 0.03]])
    direction = np.array([[1.0, 0.0, 0.0]])
    t = np.linspace(0.0, 0.1, 11)[None]  # 0.01-long intervals, voxels 0.125 long
    z = origin[:, None] + t[..., None] * direction[:, None]
    traversal = traverse_intervals(jnp.asarray(z, jnp.float32), jnp.asarray(t, jnp.float32), R, 4)
    assert visited(traversal, 0) == brute_force_voxels(origin[0], direction[0], 0.0, 0.1, R)
    assert int(np.asarray(traversal.valid).sum()) == 1


def test_an_interval_beyond_the_budget_keeps_its_first_voxels():
    """One interval across 8 voxels with a budget of 4 segments: the first 3 voxels exactly,
    then the remainder as the one voxel at its midpoint."""
    origin = np.array([[-0.5 + 1e-3, 0.01, 0.02]])
    direction = np.array([[1.0, 0.0, 0.0]])
    t = np.array([[0.0, 1.0]])
    z = origin[:, None] + t[..., None] * direction[:, None]
    traversal = traverse_intervals(jnp.asarray(z, jnp.float32), jnp.asarray(t, jnp.float32), R, 4)
    full = brute_force_voxels(origin[0], direction[0], 0.0, 1.0, R)
    got = visited(traversal, 0)
    assert len(full) == 9 and got[:3] == full[:3] and len(got) == 4
    edges = np.asarray(traversal.t_edges[0])
    remainder_mid = origin[0] + 0.5 * (edges[3] + edges[4]) * direction[0]
    assert got[3] == tuple(np.asarray(voxel_index(jnp.asarray(remainder_mid), R)))


def test_face_crossings_are_sorted_fractions_and_axis_parallel_chords_cross_one_axis():
    z_a = jnp.array([[0.01, 0.01, 0.01], [0.2, -0.3, 0.4]])
    z_b = jnp.array([[0.51, 0.01, 0.01], [-0.2, 0.3, 0.1]])
    u = np.asarray(face_crossings(z_a, z_b, R, 6))
    assert np.all(np.diff(u, axis=-1) >= 0) and np.all((u >= 0) & (u <= 1))
    # The first chord is 0.5 long along x from 0.01: faces at 0.125, 0.25, 0.375, 0.5.
    np.testing.assert_allclose(u[0], [0.23, 0.48, 0.73, 0.98, 1.0, 1.0], atol=1e-5)

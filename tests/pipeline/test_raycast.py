import numpy as np
import pytest

from pipeline.raycast import RayCaster


def _random_mesh(rng: np.random.Generator, faces: int = 60) -> tuple[np.ndarray, np.ndarray]:
    """A soup of random triangles of moderate size inside the unit cube."""
    centres = rng.uniform(-1.0, 1.0, (faces, 1, 3))
    vertices = (centres + rng.normal(0.0, 0.25, (faces, 3, 3))).reshape(-1, 3)
    return vertices, np.arange(3 * faces).reshape(faces, 3)


def _random_rays(rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Rays from a sphere of radius 4 aimed at random points near the mesh."""
    origins = rng.normal(size=(count, 3))
    origins *= 4.0 / np.linalg.norm(origins, axis=1, keepdims=True)
    directions = rng.uniform(-1.0, 1.0, (count, 3)) - origins
    return origins, directions / np.linalg.norm(directions, axis=1, keepdims=True)


def _brute_force(vertices, faces, origins, directions):
    """Möller–Trumbore against every face: first face id, barycentrics, t (and the runner-up t)."""
    v0, v1, v2 = (vertices[faces[:, k]][None] for k in range(3))  # [1, F, 3]
    e1, e2 = v1 - v0, v2 - v0
    d = directions[:, None]
    p = np.cross(d, e2)
    det = np.sum(e1 * p, axis=-1)
    s = origins[:, None] - v0
    u = np.sum(s * p, axis=-1) / det
    q = np.cross(s, e1)
    v = np.sum(d * q, axis=-1) / det
    t = np.sum(e2 * q, axis=-1) / det
    valid = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
    t = np.where(valid, t, np.inf)
    order = np.argsort(t, axis=1)
    rows = np.arange(len(origins))
    first, second = order[:, 0], order[:, 1]
    t_first = t[rows, first]
    hit = np.isfinite(t_first)
    bary = np.stack([1 - u[rows, first] - v[rows, first], u[rows, first], v[rows, first]], -1)
    return np.where(hit, first, -1), np.where(hit[:, None], bary, 0.0), t_first, t[rows, second]


def _clear_cases(ref_t, ref_t2, ref_bary):
    """Rays whose answer is unambiguous in float32: not grazing an edge, no near-tie in depth."""
    missed = ~np.isfinite(ref_t)
    edge_margin = np.min(ref_bary, axis=1) > 1e-4
    no_tie = ~np.isfinite(ref_t2) | (ref_t2 - np.where(missed, 0.0, ref_t) > 1e-4)
    return missed | (edge_margin & no_tie)


def test_cast_matches_brute_force():
    rng = np.random.default_rng(0)
    vertices, faces = _random_mesh(rng)
    origins, directions = _random_rays(rng, 3000)
    ref_face, ref_bary, ref_t, ref_t2 = _brute_force(vertices, faces, origins, directions)
    hits = RayCaster(vertices, faces, chunk_size=257, threads=2).cast(origins, directions)
    clear = _clear_cases(ref_t, ref_t2, ref_bary)
    assert clear.mean() > 0.9 and (ref_face[clear] >= 0).sum() > 500
    np.testing.assert_array_equal(hits.face_id[clear], ref_face[clear])
    hit = clear & (ref_face >= 0)
    np.testing.assert_allclose(hits.barycentric[hit], ref_bary[hit], atol=1e-4)
    np.testing.assert_allclose(hits.t[hit], ref_t[hit], rtol=1e-5)


def test_misses_are_marked():
    rng = np.random.default_rng(1)
    vertices, faces = _random_mesh(rng)
    origins, directions = _random_rays(rng, 500)
    hits = RayCaster(vertices, faces).cast(origins, -directions)  # pointing away from the mesh
    assert (hits.face_id == -1).all() and np.isinf(hits.t).all()
    assert not hits.hit.any() and (hits.barycentric == 0).all()
    assert hits.face_id.dtype == np.int32 and hits.barycentric.dtype == np.float32


def test_hit_points_are_barycentric_combinations():
    rng = np.random.default_rng(2)
    vertices, faces = _random_mesh(rng)
    origins, directions = _random_rays(rng, 2000)
    hits = RayCaster(vertices, faces).cast(origins, directions)
    hit = hits.hit
    along_ray = origins[hit] + hits.t[hit, None] * directions[hit]
    corners = vertices[faces[hits.face_id[hit]]]  # [H, 3, 3]
    on_face = np.einsum("hk,hkc->hc", hits.barycentric[hit], corners)
    np.testing.assert_allclose(on_face, along_ray, atol=1e-5)
    np.testing.assert_allclose(hits.barycentric[hit].sum(axis=1), 1.0, atol=1e-6)


def test_occluded_agrees_with_cast():
    rng = np.random.default_rng(3)
    vertices, faces = _random_mesh(rng)
    origins, directions = _random_rays(rng, 2000)
    caster = RayCaster(vertices, faces, chunk_size=300)
    hits = caster.cast(origins, directions)
    np.testing.assert_array_equal(caster.occluded(origins, directions), hits.hit)
    limits = rng.uniform(2.0, 6.0, len(origins))
    clear = np.abs(hits.t - limits) > 1e-3
    blocked = caster.occluded(origins, directions, limits)
    np.testing.assert_array_equal(blocked[clear], (hits.t < limits)[clear])


def test_empty_batch_and_bad_shapes():
    vertices, faces = _random_mesh(np.random.default_rng(4), faces=3)
    caster = RayCaster(vertices, faces)
    hits = caster.cast(np.zeros((0, 3)), np.zeros((0, 3)))
    assert hits.face_id.shape == (0,) and hits.barycentric.shape == (0, 3)
    with pytest.raises(ValueError):
        caster.cast(np.zeros((2, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError):
        RayCaster(vertices, np.zeros((0, 3), int))


def test_one_shared_direction():
    rng = np.random.default_rng(5)
    vertices, faces = _random_mesh(rng)
    origins = rng.uniform(-1.5, 1.5, (400, 3))
    origins[:, 2] = -3.0
    caster = RayCaster(vertices, faces, chunk_size=128)
    up = np.array([0.0, 0.0, 1.0])
    shared = caster.cast(origins, up)
    each = caster.cast(origins, np.broadcast_to(up, origins.shape))
    np.testing.assert_array_equal(shared.face_id, each.face_id)
    np.testing.assert_array_equal(caster.occluded(origins, up), each.hit)
    assert caster.occluded(np.zeros((0, 3)), up).shape == (0,)

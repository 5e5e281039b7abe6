import numpy as np
import pytest
import trimesh

from pipeline import mesh_distance
from pipeline.mesh_distance import (
    closest_point_on_triangle,
    point_to_mesh,
    sample_surface,
    surface_distance,
)


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.sum(x * y, axis=-1)


def _closest_on_segment(p, start, end):
    direction = end - start
    length = np.maximum(_dot(direction, direction), 1e-300)
    return start + np.clip(_dot(p - start, direction) / length, 0, 1)[:, None] * direction


def _reference_closest(p, a, b, c):
    """[M, 3] closest points by another route than Ericson's: the projection onto the plane
    where it falls inside the triangle, else the nearest of the edges' closest points."""
    candidates = [_closest_on_segment(p, s, e) for s, e in ((a, b), (b, c), (c, a))]
    e1, e2 = b - a, c - a
    normal = np.cross(e1, e2)
    square = _dot(normal, normal)
    flat = square > 1e-24 * _dot(e1, e1) * _dot(e2, e2)
    with np.errstate(divide="ignore", invalid="ignore"):
        q = p - (_dot(p - a, normal) / square)[:, None] * normal
        r = q - a
        d00, d01, d11 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
        v = (d11 * _dot(r, e1) - d01 * _dot(r, e2)) / square
        w = (d00 * _dot(r, e2) - d01 * _dot(r, e1)) / square
    inside = flat & (v >= 0) & (w >= 0) & (v + w <= 1)
    candidates.append(np.where(inside[:, None], q, candidates[0]))
    stacked = np.stack(candidates)  # [4, M, 3]
    nearest = np.argmin(np.linalg.norm(stacked - p, axis=-1), axis=0)
    return stacked[nearest, np.arange(len(p))]


def _brute_force_distance(points, vertices, faces):
    """[N] distance from each point to every face, least of them, by the reference."""
    n, f = len(points), len(faces)
    p = np.repeat(points, f, axis=0)
    a, b, c = (np.tile(vertices[faces[:, i]], (n, 1)) for i in range(3))
    gaps = np.linalg.norm(p - _reference_closest(p, a, b, c), axis=-1)
    return gaps.reshape(n, f).min(axis=1)


def _random_triangles(rng: np.random.Generator, count: int):
    """Corners a, b, c [count, 3] of triangles of every shape: acute, obtuse, slivers."""
    a, b, c = rng.normal(size=(3, count, 3))
    thin = rng.random(count) < 0.2  # a fifth are slivers: c near the line ab
    c[thin] = a[thin] + rng.random((thin.sum(), 1)) * (b - a)[thin] + 1e-3 * c[thin]
    return a, b, c


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _jittered_sphere(rng: np.random.Generator, subdivisions: int = 2):
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    return sphere.vertices + rng.normal(0.0, 0.05, sphere.vertices.shape), sphere.faces


def _mixed_soup(rng: np.random.Generator, faces: int = 150):
    """Triangles of sizes spread over two orders of magnitude, and three huge ones: enough to
    make the index subdivide."""
    centres = rng.uniform(-1.0, 1.0, (faces, 1, 3))
    sizes = 0.05 * np.exp(rng.normal(0.0, 0.7, (faces, 1, 1)))
    sizes[:3] = 3.0
    vertices = (centres + sizes * rng.normal(size=(faces, 3, 3))).reshape(-1, 3)
    return vertices, np.arange(3 * faces).reshape(faces, 3)


def _planar_grid(cells: int = 12):
    """A flat square of cells x cells squares, two triangles each, in z = 0: a regular lattice
    of equidistant centroids, to try ties."""
    x, y = np.meshgrid(np.arange(cells + 1), np.arange(cells + 1), indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1) / cells
    corner = (np.arange(cells)[:, None] * (cells + 1) + np.arange(cells)[None]).ravel()
    step = cells + 1
    lower = np.stack([corner, corner + step, corner + 1], axis=-1)
    upper = np.stack([corner + 1, corner + step, corner + step + 1], axis=-1)
    return vertices, np.concatenate([lower, upper])


def test_closest_point_matches_reference_on_random_triangles():
    rng = np.random.default_rng(0)
    a, b, c = _random_triangles(rng, 4000)
    points = 2.0 * rng.normal(size=(4000, 3))
    ours = closest_point_on_triangle(points, a, b, c)
    np.testing.assert_allclose(ours, _reference_closest(points, a, b, c), atol=1e-9)


def test_closest_point_in_each_voronoi_region_is_the_expected_feature():
    rng = np.random.default_rng(1)
    a, b, c = _random_triangles(rng, 500)
    for first, second, third in ((a, b, c), (b, c, a), (c, a, b)):
        normal = _unit(np.cross(second - first, third - first))
        lift = rng.normal(size=(len(a), 1)) * normal
        # corner region of `first`: away from both its edges
        away = -_unit(_unit(second - first) + _unit(third - first))
        corner = first + rng.uniform(0.01, 2.0, (len(a), 1)) * away + lift
        np.testing.assert_allclose(closest_point_on_triangle(corner, a, b, c), first, atol=1e-9)
        # edge region of first-second: across the edge from `third`
        foot = first + rng.uniform(0.05, 0.95, (len(a), 1)) * (second - first)
        out = _unit(np.cross(second - first, normal))
        out *= -np.sign(_dot(out, third - first))[:, None]
        edge = foot + rng.uniform(0.01, 2.0, (len(a), 1)) * out + lift
        np.testing.assert_allclose(closest_point_on_triangle(edge, a, b, c), foot, atol=1e-9)
    weights = rng.dirichlet(np.ones(3), len(a))
    inner = weights[:, :1] * a + weights[:, 1:2] * b + weights[:, 2:] * c
    fat = np.linalg.norm(np.cross(b - a, c - a), axis=-1) > 1e-2  # slivers' normals are shaky
    above = inner + rng.normal(size=(len(a), 1)) * _unit(np.cross(b - a, c - a))
    ours = closest_point_on_triangle(above, a, b, c)
    np.testing.assert_allclose(ours[fat], inner[fat], atol=1e-9)


def test_closest_point_is_no_farther_than_dense_samples_of_the_triangle():
    rng = np.random.default_rng(2)
    n = 200
    i, j = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = i + j <= n
    v, w = i[keep] / n, j[keep] / n
    for a, b, c in zip(*_random_triangles(rng, 12), strict=True):
        samples = a + v[:, None] * (b - a) + w[:, None] * (c - a)  # [S, 3]
        points = 1.5 * rng.normal(size=(40, 3))
        sampled = np.linalg.norm(points[:, None] - samples[None], axis=-1).min(axis=1)
        exact = np.linalg.norm(points - closest_point_on_triangle(points, a, b, c), axis=-1)
        spacing = max(np.linalg.norm(x - y) for x, y in ((a, b), (b, c), (c, a))) / n
        assert np.all(exact <= sampled + 1e-12)
        assert np.all(sampled - exact <= spacing)


def test_closest_point_on_degenerate_triangles_is_on_their_segment():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(2, 300, 3))
    c = a + rng.uniform(-0.5, 1.5, (300, 1)) * (b - a)  # collinear, inside or beyond ab
    c[:50] = a[:50]  # two corners coincide
    a[50:80], b[50:80], c[50:80] = a[50:80], a[50:80], a[50:80]  # a point
    points = rng.normal(size=(300, 3))
    ours = closest_point_on_triangle(points, a, b, c)
    np.testing.assert_allclose(ours, _reference_closest(points, a, b, c), atol=1e-9)


def test_point_to_mesh_matches_brute_force_on_a_jittered_sphere():
    rng = np.random.default_rng(4)
    vertices, faces = _jittered_sphere(rng)
    points = np.concatenate(
        [
            rng.uniform(-2.0, 2.0, (300, 3)),  # inside and around
            50.0 * _unit(rng.normal(size=(20, 3))),  # far away
            vertices[:20],  # on corners
        ]
    )
    np.testing.assert_allclose(
        point_to_mesh(points, vertices, faces),
        _brute_force_distance(points, vertices, faces),
        rtol=1e-12,
        atol=1e-12,
    )


def test_an_upper_bound_clips_the_distance_and_nothing_else():
    """Against brute force on the mixed soup (subdivided proxies), at bounds below, across and
    above the points' distances."""
    rng = np.random.default_rng(8)
    vertices, faces = _mixed_soup(rng)
    points = np.concatenate([rng.uniform(-2.0, 2.0, (300, 3)), 20.0 * rng.normal(size=(20, 3))])
    exact = _brute_force_distance(points, vertices, faces)
    for bound in (0.01, 0.1, float(np.median(exact)), 100.0):
        np.testing.assert_allclose(
            point_to_mesh(points, vertices, faces, upper_bound=bound),
            np.minimum(exact, bound),
            rtol=1e-12,
            atol=1e-12,
        )
    with pytest.raises(ValueError, match="upper_bound"):
        point_to_mesh(points, vertices, faces, upper_bound=0.0)


def test_point_to_mesh_is_zero_on_the_surface():
    rng = np.random.default_rng(5)
    vertices, faces = _jittered_sphere(rng)
    points = sample_surface(vertices, faces, 2000, seed=1)
    assert np.all(point_to_mesh(points, vertices, faces) < 1e-12)


def test_point_to_mesh_matches_brute_force_on_faces_of_mixed_sizes():
    rng = np.random.default_rng(6)
    vertices, faces = _mixed_soup(rng)
    assert len(mesh_distance._build_index(vertices, faces).owner) > len(faces)  # subdivided
    points = np.concatenate([rng.uniform(-2.0, 2.0, (300, 3)), 20 * rng.normal(size=(10, 3))])
    np.testing.assert_allclose(
        point_to_mesh(points, vertices, faces),
        _brute_force_distance(points, vertices, faces),
        rtol=1e-12,
        atol=1e-12,
    )


def test_point_to_mesh_matches_brute_force_with_ties_on_a_lattice():
    vertices, faces = _planar_grid()
    x, y, z = np.meshgrid(np.linspace(-0.2, 1.2, 15), np.linspace(-0.2, 1.2, 15), [0.0, 0.3])
    points = np.stack([x.ravel(), y.ravel(), z.ravel()], axis=-1)
    np.testing.assert_allclose(
        point_to_mesh(points, vertices, faces),
        _brute_force_distance(points, vertices, faces),
        atol=1e-12,
    )


@pytest.mark.parametrize("face_count", [1, 3])
def test_point_to_mesh_on_fewer_faces_than_first_neighbours(face_count):
    rng = np.random.default_rng(7)
    vertices = rng.normal(size=(3 * face_count, 3))
    faces = np.arange(3 * face_count).reshape(-1, 3)
    points = 3.0 * rng.normal(size=(50, 3))
    np.testing.assert_allclose(
        point_to_mesh(points, vertices, faces),
        _brute_force_distance(points, vertices, faces),
        atol=1e-12,
    )


def test_index_proxies_cover_every_face_within_the_radius():
    rng = np.random.default_rng(8)
    vertices, faces = _mixed_soup(rng, faces=40)
    index = mesh_distance._build_index(vertices, faces)
    proxies = index.tree.data
    for face in range(len(faces)):
        a, b, c = vertices[faces[face]]
        u, v = rng.dirichlet(np.ones(3), 400)[:, 1:].T
        points = a + u[:, None] * (b - a) + v[:, None] * (c - a)
        own = proxies[index.owner == face]
        gaps = np.linalg.norm(points[:, None] - own[None], axis=-1).min(axis=1)
        assert np.all(gaps <= index.radius)


def test_sample_surface_is_on_the_surface_and_deterministic():
    rng = np.random.default_rng(9)
    vertices, faces = _jittered_sphere(rng)
    first = sample_surface(vertices, faces, 1000, seed=3)
    assert first.shape == (1000, 3)
    np.testing.assert_array_equal(first, sample_surface(vertices, faces, 1000, seed=3))
    assert not np.allclose(first, sample_surface(vertices, faces, 1000, seed=4))
    assert np.all(point_to_mesh(first, vertices, faces) < 1e-12)


def test_sample_surface_is_weighted_by_area():
    # two triangles in z = 0 and z = 1, of areas 1 and 3; and a degenerate one, never sampled
    small = [[0, 0, 0], [2, 0, 0], [0, 1, 0]]
    large = [[0, 0, 1], [3, 0, 1], [0, 2, 1]]
    line = [[0, 0, 2], [1, 0, 2], [2, 0, 2]]
    vertices = np.array(small + large + line, np.float64)
    points = sample_surface(vertices, np.arange(9).reshape(3, 3), 20_000, seed=0)
    assert not np.any(points[:, 2] == 2)
    assert np.mean(points[:, 2] == 1) == pytest.approx(0.75, abs=0.015)


def test_surface_distance_of_a_mesh_to_itself_is_zero():
    rng = np.random.default_rng(10)
    vertices, faces = _jittered_sphere(rng)
    result = surface_distance(vertices, faces, vertices, faces, samples=2000)
    assert result["mean"] < 1e-12 and result["hausdorff"] < 1e-12
    assert result["samples"] == 2000


def test_surface_distance_is_symmetric_in_its_arguments():
    rng = np.random.default_rng(11)
    a_vertices, a_faces = _jittered_sphere(rng)
    b_vertices, b_faces = _jittered_sphere(rng, subdivisions=1)
    forward = surface_distance(a_vertices, a_faces, b_vertices, b_faces, samples=3000, seed=2)
    backward = surface_distance(b_vertices, b_faces, a_vertices, a_faces, samples=3000, seed=2)
    assert forward["mean"] == backward["mean"] and forward["mean"] > 0
    assert forward["hausdorff"] == backward["hausdorff"]
    assert forward["mean_a_to_b"] == backward["mean_b_to_a"]
    assert forward["mean_b_to_a"] == backward["mean_a_to_b"]


def test_surface_distance_of_concentric_spheres_is_the_gap():
    inner = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    outer = trimesh.creation.icosphere(subdivisions=4, radius=1.1)
    result = surface_distance(inner.vertices, inner.faces, outer.vertices, outer.faces, 20_000)
    # flat faces sit inside their sphere by up to ~1e-3 (the sagitta): that is the tolerance
    assert result["mean"] == pytest.approx(0.1, abs=3e-3)
    assert result["hausdorff"] == pytest.approx(0.1, abs=3e-3)
    assert result["hausdorff"] >= result["mean"]


def _triangle():
    return np.eye(3), np.array([[0, 1, 2]])


@pytest.mark.parametrize(
    ("vertices", "faces", "message"),
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), r"vertices must be \[V, 3\]"),
        (np.eye(3), np.array([[0, 1, 2, 0]]), r"faces must be \[F, 3\]"),
        (np.eye(3), np.array([[0.0, 1.0, 2.0]]), "integer vertex indices"),
        (np.eye(3), np.zeros((0, 3), np.int64), "no faces"),
        (np.eye(3), np.array([[0, 1, 3]]), "outside 0..2"),
        (np.array([[0, 0, 0], [1, 0, 0], [0, np.nan, 0]]), np.array([[0, 1, 2]]), "finite"),
    ],
)
def test_bad_meshes_raise(vertices, faces, message):
    with pytest.raises(ValueError, match=message):
        point_to_mesh(np.zeros((1, 3)), vertices, faces)
    with pytest.raises(ValueError, match=message):
        sample_surface(vertices, faces, 10)


def test_bad_points_and_counts_raise():
    vertices, faces = _triangle()
    with pytest.raises(ValueError, match=r"points must be \[N, 3\]"):
        point_to_mesh(np.zeros((4, 2)), vertices, faces)
    with pytest.raises(ValueError, match="points must be finite"):
        point_to_mesh(np.full((1, 3), np.inf), vertices, faces)
    with pytest.raises(ValueError, match="count must be a positive integer"):
        sample_surface(vertices, faces, 0)
    with pytest.raises(ValueError, match="zero surface area"):
        sample_surface(np.zeros((3, 3)), faces, 10)
    with pytest.raises(ValueError, match="samples must be a positive integer"):
        surface_distance(vertices, faces, vertices, faces, samples=0)

"""Vertex-cache ordering keeps the mesh and lowers the FIFO miss ratio; `acmr` is a plain FIFO."""

from collections import deque

import numpy as np
import pytest

from pipeline.vertex_cache import acmr, optimise_order


def brute_force_acmr(faces: np.ndarray, cache_size: int) -> float:
    """FIFO of `cache_size` entries fed one index at a time: a hit changes nothing, a miss
    pushes the vertex and drops the oldest when full. Misses / triangles."""
    fifo, cached, misses = deque(), set(), 0
    for index in faces.reshape(-1).tolist():
        if index in cached:
            continue
        misses += 1
        fifo.append(index)
        cached.add(index)
        if len(fifo) > cache_size:
            cached.remove(fifo.popleft())
    return misses / len(faces)


def grid_mesh(n: int) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid of points in the plane z = 0, two counter-clockwise triangles a cell,
    in row-major order: vertices [n*n, 3] float32, faces [2(n-1)^2, 3] int32."""
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    vertices = np.stack([i, j, np.zeros_like(i)], -1).reshape(-1, 3).astype(np.float32)
    corner = (i[:-1, :-1] * n + j[:-1, :-1]).reshape(-1)
    lower = np.stack([corner, corner + n, corner + 1], 1)
    upper = np.stack([corner + 1, corner + n, corner + n + 1], 1)
    return vertices, np.concatenate([lower, upper]).astype(np.int32)


def oriented_triangles(faces: np.ndarray) -> list[tuple[int, int, int]]:
    """Each triangle rotated so its smallest index comes first (orientation kept), sorted."""
    shift = np.argmin(faces, axis=1)[:, None]
    rotated = np.take_along_axis(faces, (shift + np.arange(3)) % 3, axis=1)
    return sorted(map(tuple, rotated.tolist()))


def random_mesh(rng: np.random.Generator, vertex_count: int, face_count: int):
    vertices = rng.normal(size=(vertex_count, 3)).astype(np.float32)
    return vertices, rng.integers(0, vertex_count, (face_count, 3)).astype(np.int32)


@pytest.mark.parametrize("cache_size", [16, 32])
@pytest.mark.parametrize("seed", range(4))
def test_acmr_matches_brute_force_fifo(cache_size, seed):
    rng = np.random.default_rng(seed)
    # Few vertices, so hits, evictions and repeated corners all happen.
    _, faces = random_mesh(rng, vertex_count=int(rng.integers(20, 80)), face_count=300)
    assert acmr(faces, cache_size) == pytest.approx(brute_force_acmr(faces, cache_size))


@pytest.mark.parametrize("cache_size", [16, 32])
def test_acmr_matches_brute_force_fifo_on_an_optimised_grid(cache_size):
    _, faces = optimise_order(*grid_mesh(30))[:2]
    assert acmr(faces, cache_size) == pytest.approx(brute_force_acmr(faces, cache_size))


def test_optimise_order_keeps_the_oriented_triangles_and_positions():
    vertices, faces = random_mesh(np.random.default_rng(0), vertex_count=500, face_count=2000)
    new_vertices, new_faces, remap = optimise_order(vertices, faces)
    assert new_faces.dtype == np.int32 and new_faces.shape == faces.shape
    assert np.array_equal(np.sort(remap), np.arange(len(vertices)))
    np.testing.assert_array_equal(new_vertices[remap], vertices)
    assert oriented_triangles(new_faces) == oriented_triangles(remap[faces])


def test_optimise_order_numbers_vertices_in_first_use_order():
    vertices, faces = random_mesh(np.random.default_rng(1), vertex_count=300, face_count=400)
    faces = faces[faces.max(axis=1) < 250]  # leaves vertices 250.. unused
    _, new_faces, remap = optimise_order(vertices, faces)
    flat = new_faces.reshape(-1)
    _, first = np.unique(flat, return_index=True)
    used = len(first)
    assert np.array_equal(flat[np.sort(first)], np.arange(used))
    unused = np.setdiff1d(np.arange(len(vertices)), faces)
    assert np.array_equal(remap[unused], np.arange(used, len(vertices)))


def test_optimise_order_lowers_acmr_on_a_grid():
    vertices, faces = grid_mesh(200)
    shuffled = faces[np.random.default_rng(0).permutation(len(faces))]
    _, optimised, _ = optimise_order(vertices, shuffled)
    assert acmr(optimised, 32) <= 0.7
    assert acmr(optimised, 32) < acmr(shuffled, 32)
    assert acmr(optimised, 16) < acmr(shuffled, 16)


@pytest.mark.parametrize(
    ("faces", "message"),
    [
        (np.zeros((0, 3), np.int32), "empty"),
        (np.zeros((4, 4), np.int32), r"shape \[F, 3\]"),
        (np.zeros((2, 3), np.float32), "integer"),
        (np.array([[0, 1, -1]], np.int32), r"must lie in \[0, 3\)"),
        (np.array([[0, 1, 3]], np.int32), r"must lie in \[0, 3\)"),
    ],
)
def test_optimise_order_rejects_bad_faces(faces, message):
    with pytest.raises(ValueError, match=message):
        optimise_order(np.zeros((3, 3), np.float32), faces)


@pytest.mark.parametrize(
    ("vertices", "message"), [(np.zeros((0, 3)), "empty"), (np.zeros(9), r"shape \[V, 3\]")]
)
def test_optimise_order_rejects_bad_vertices(vertices, message):
    with pytest.raises(ValueError, match=message):
        optimise_order(vertices, np.array([[0, 1, 2]], np.int32))


def test_acmr_rejects_bad_input():
    with pytest.raises(ValueError, match="empty"):
        acmr(np.zeros((0, 3), np.int32), 16)
    with pytest.raises(ValueError, match="cache_size"):
        acmr(np.array([[0, 1, 2]], np.int32), 2)
    with pytest.raises(ValueError, match="must lie"):
        acmr(np.array([[0, 1, -2]], np.int32), 16)

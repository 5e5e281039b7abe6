import numpy as np
import pytest
import trimesh
from skimage.measure import marching_cubes

from pipeline.analytic_sdf import BumpySphere
from pipeline.quadric_simplification import (
    border_vertices,
    chunk_mesh,
    merge_chunks,
    simplify,
    simplify_chunk,
    split_chunks,
    target_face_count,
)


@pytest.fixture(scope="module")
def bumpy():
    """A closed bumpy sphere, about 50k faces."""
    n = 72
    axis = np.linspace(-1.3, 1.3, n, dtype=np.float32)
    points = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1).reshape(-1, 3)
    values = BumpySphere()(points).reshape(n, n, n)
    vertices, faces, _, _ = marching_cubes(values, 0.0, spacing=(axis[1] - axis[0],) * 3)
    mesh = trimesh.Trimesh(vertices - 1.3, faces)  # merges marching cubes' duplicates
    assert mesh.is_watertight
    return mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32)


def _watertight(vertices, faces) -> bool:
    return trimesh.Trimesh(vertices, faces, process=False).is_watertight


def test_one_call_reaches_the_target_and_stays_closed(bumpy):
    vertices, faces = bumpy
    out = simplify(vertices, faces, len(faces) // 5)
    assert len(faces) // 5 * 0.95 <= len(out.faces) <= len(faces) // 5
    assert out.vertices.dtype == np.float32 and out.faces.dtype == np.int32
    assert _watertight(out.vertices, out.faces)
    same = simplify(vertices, faces, len(faces) + 10)
    assert np.array_equal(same.faces, faces)


@pytest.mark.parametrize("chunks", [1, 2, 3, 8])
def test_chunks_are_equal_and_spatially_coherent(bumpy, chunks):
    vertices, faces = bumpy
    labels = split_chunks(vertices, faces, chunks)
    sizes = np.bincount(labels, minlength=chunks)
    assert len(sizes) == chunks and sizes.min() > 0.8 * len(faces) / chunks
    # coherent: a chunk's faces share few vertices with other chunks
    for c in range(chunks):
        part_vertices, _ = chunk_mesh(vertices, faces, labels, c)
        assert len(part_vertices) < 1.2 * sizes[c] / 2 + 200


def test_a_chunk_border_is_held_fixed(bumpy):
    vertices, faces = bumpy
    labels = split_chunks(vertices, faces, 2)
    points, own = chunk_mesh(vertices, faces, labels, 0)
    border = points[border_vertices(own, len(points))]
    out = simplify_chunk(vertices, faces, labels, 0, 0.2)
    kept = {tuple(p) for p in out.vertices}
    assert len(border) > 50 and all(tuple(p) in kept for p in border)
    assert len(out.faces) < 0.3 * len(own)


@pytest.mark.parametrize("chunks", [2, 5])
def test_merged_chunks_are_crack_free_and_close_to_the_target(bumpy, chunks):
    vertices, faces = bumpy
    labels = split_chunks(vertices, faces, chunks)
    parts = [simplify_chunk(vertices, faces, labels, c, 0.2) for c in range(chunks)]
    merged = merge_chunks(parts)
    assert _watertight(merged.vertices, merged.faces)
    assert len(merged.faces) == sum(len(p.faces) for p in parts)
    assert 0.18 * len(faces) < len(merged.faces) < 0.3 * len(faces)  # seams stay dense
    assert len(np.unique(merged.faces)) == len(merged.vertices)  # no unused vertices


def test_border_vertices_of_an_open_mesh_match_brute_force():
    mesh = trimesh.creation.icosphere(subdivisions=2)
    faces = mesh.faces[mesh.vertices[mesh.faces].mean(axis=1)[:, 2] > 0.2]
    got = np.flatnonzero(border_vertices(faces, len(mesh.vertices)))
    edges = {}
    for f in faces:
        for a, b in ((f[0], f[1]), (f[1], f[2]), (f[2], f[0])):
            key = (min(a, b), max(a, b))
            edges[key] = edges.get(key, 0) + 1
    expected = sorted({v for e, n in edges.items() if n == 1 for v in e})
    assert got.tolist() == expected and len(expected) > 5


def test_target_face_count():
    assert target_face_count(1000, None, None) == 1000
    assert target_face_count(1000, None, 0.25) == 250
    assert target_face_count(1000, 300, 0.25) == 300
    assert target_face_count(1000, 5000, None) == 1000


def test_bad_meshes_are_refused():
    with pytest.raises(ValueError, match="no faces"):
        simplify(np.zeros((3, 3)), np.zeros((0, 3), np.int32), 1)
    with pytest.raises(ValueError, match=r"\[V, 3\]"):
        split_chunks(np.zeros((3, 2)), np.zeros((1, 3), np.int32), 2)
    with pytest.raises(ValueError, match="chunks"):
        split_chunks(np.zeros((3, 3)), np.array([[0, 1, 2]]), 0)

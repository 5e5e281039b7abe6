"""Geometry scores: properties on a scene whose distances are known, against brute force."""

import numpy as np
import pytest
import trimesh

from pipeline.errors import InputError
from pipeline.geometry_metrics import (
    FLOATER_DISTANCE,
    TrueSurface,
    faces_in_box,
    read_sample_truth,
    score_geometry,
    thin_recall,
)


def scene() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 2 x 2 x 1 box on a 6 x 6 ground slab, and a thin rod (radius 0.01) hanging 0.1 above
    the slab, 2 or more from the box: (vertices, faces, the rod's face ids)."""
    parts = [
        trimesh.creation.box((6.0, 6.0, 0.2)).apply_translation((0, 0, -0.1)),
        trimesh.creation.box((2.0, 2.0, 1.0)).apply_translation((-1.0, 0, 0.5)),
        trimesh.creation.cylinder(0.01, 1.5, sections=8).apply_translation((2.0, 2.0, 0.85)),
    ]
    mesh = trimesh.util.concatenate(parts)
    rod = np.arange(len(mesh.faces) - len(parts[2].faces), len(mesh.faces))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces), rod


@pytest.fixture(scope="module")
def truth() -> TrueSurface:
    return TrueSurface(*scene())


def test_the_truth_scores_perfectly_against_itself(truth):
    figures = score_geometry(truth.vertices, truth.faces, truth, voxel=0.01, points=20_000)
    assert figures["chamfer"] < 1e-9 and figures["thin_recall_2_voxels"] == 1.0
    assert figures["floater_faces"] == 0.0 and figures["background_faces"] == 0.0


def test_a_lifted_copy_is_off_by_the_lift(truth):
    """Raised by 0.05, every point of the copy's slab top and box top is 0.05 from the truth; the
    sides are closer. So both ways are at most the lift, and most of the area (the slab's top)
    is at the lift exactly."""
    lift = 0.05
    figures = score_geometry(truth.vertices + (0, 0, lift), truth.faces, truth, 0.01, 20_000)
    for way in ("accuracy", "completeness"):
        assert 0.5 * lift < figures[way] * truth.diagonal <= lift + 1e-9


def test_floaters_and_background_are_counted_apart(truth):
    """A small pair of triangles hangs in the box, 0.6 from every true surface (a floater), and
    another pair lies far outside the box (background, not scored)."""
    quad = np.array([[0.0, 0.0, 0.0], [0.05, 0.0, 0.0], [0.0, 0.05, 0.0], [0.05, 0.05, 0.0]])
    floater = quad + (1.0, -2.0, 0.6)  # 0.6 above the slab, 1 from the box and 1.4 from the rod
    far = quad + (50.0, 0.0, 0.0)
    vertices = np.concatenate([truth.vertices, floater, far])
    n = len(truth.vertices)
    extra = np.array([[0, 1, 2], [1, 3, 2]])
    faces = np.concatenate([truth.faces, extra + n, extra + n + 4])
    assert 0.6 > FLOATER_DISTANCE * truth.diagonal  # the floater is far enough to count
    figures = score_geometry(vertices, faces, truth, 0.01, 20_000)
    assert figures["faces_in_box"] == len(truth.faces) + 2
    assert figures["floater_faces"] == pytest.approx(2 / (len(truth.faces) + 2))
    assert figures["background_faces"] == pytest.approx(2 / len(faces))
    # the far pair is not scored: accuracy stays near zero
    assert figures["accuracy"] * truth.diagonal < 1e-3


def test_thin_recall_counts_the_rod_points_within_the_tolerance(truth):
    """The rod is 0.1 or more from every other surface and under 3 from all of them: without
    it, none of its points is within 0.02 of the rest and all are within 3; with it, all are."""
    keep = np.setdiff1d(np.arange(len(truth.faces)), truth.thin_faces)
    assert thin_recall(truth.vertices, truth.faces[keep], truth, 0.02, 2000) == 0.0
    assert thin_recall(truth.vertices, truth.faces[keep], truth, 3.0, 2000) == 1.0
    assert thin_recall(truth.vertices, truth.faces, truth, 0.02, 2000) == 1.0


def test_faces_in_box_matches_a_loop():
    rng = np.random.default_rng(0)
    vertices = rng.uniform(-2, 2, (300, 3))
    faces = rng.integers(0, 300, (200, 3))
    box = np.array([[-1.0, -1.0, -1.0], [1.0, 0.5, 1.5]])
    expected = [
        all(box[0][a] <= vertices[f].mean(axis=0)[a] <= box[1][a] for a in range(3)) for f in faces
    ]
    assert faces_in_box(vertices, faces, box).tolist() == expected


def test_reading_the_truth(tmp_path, truth):
    with pytest.raises(InputError, match="kiln sample"):
        read_sample_truth(tmp_path)
    trimesh.Trimesh(truth.vertices, truth.faces, process=False).export(tmp_path / "mesh.ply")
    np.save(tmp_path / "thin_faces.npy", truth.thin_faces)
    read = read_sample_truth(tmp_path)
    assert np.allclose(read.vertices, truth.vertices) and (read.faces == truth.faces).all()
    assert (read.thin_faces == truth.thin_faces).all()

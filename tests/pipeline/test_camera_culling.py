import numpy as np
import pytest
import trimesh

from pipeline.camera_culling import cull, dilate, seen_mask
from pipeline.cameras import Camera, look_at
from pipeline.dataset import holdout_split
from pipeline.rasteriser import rasterise
from pipeline.raycast import RayCaster
from pipeline.sample_scene import build_scene, orbit_cameras


def _brute_force_dilate(faces: np.ndarray, keep: np.ndarray, rings: int) -> np.ndarray:
    keep = keep.copy()
    for _ in range(rings):
        kept_vertices = {int(v) for f in faces[keep] for v in f}
        keep = np.array(
            [k or any(int(v) in kept_vertices for v in f) for f, k in zip(faces, keep, strict=True)]
        )
    return keep


@pytest.mark.parametrize("rings", [0, 1, 3])
def test_dilate_matches_brute_force(rings):
    mesh = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(rings)
    keep = rng.random(len(mesh.faces)) < 0.05
    got = dilate(mesh.faces, keep, rings)
    assert np.array_equal(got, _brute_force_dilate(mesh.faces, keep, rings))
    assert np.all(got[keep])


def test_seen_mask_is_the_union_of_the_views():
    mask = seen_mask(6, [np.array([0, 2]), np.array([2, 5]), np.array([], np.int64)])
    assert mask.tolist() == [True, False, True, False, False, True]


def test_cull_keeps_the_kept_faces_and_only_their_vertices():
    mesh = trimesh.creation.icosphere(subdivisions=1)
    keep = np.zeros(len(mesh.faces), bool)
    keep[[3, 7, 8]] = True
    vertices, faces, kept = cull(mesh.vertices, mesh.faces, keep)
    assert len(faces) == 3 and len(vertices) == len(kept) == len(np.unique(mesh.faces[keep]))
    assert np.array_equal(vertices[faces], mesh.vertices[mesh.faces[keep]])


def test_culling_the_unseen_back_changes_no_training_pixel():
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.6)
    inner = trimesh.creation.icosphere(subdivisions=2, radius=0.3)  # hidden inside: never seen
    mesh = trimesh.util.concatenate([sphere, inner])
    cameras = [
        Camera(
            50.0, 50.0, 32.0, 24.0, 64, 48, look_at((3 * np.cos(a), 3 * np.sin(a), 0.5), (0, 0, 0))
        )
        for a in np.linspace(0.0, np.pi / 2, 3)  # a quarter of the way round
    ]
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    before = [rasterise(caster, c) for c in cameras]
    keep = dilate(mesh.faces, seen_mask(len(mesh.faces), (r.seen_faces() for r in before)), 1)
    vertices, faces, _ = cull(mesh.vertices, mesh.faces, keep)
    assert not keep[len(sphere.faces) :].any()  # nothing of the hidden sphere survives
    assert 0.3 < 1 - len(faces) / len(mesh.faces) < 0.9
    culled = RayCaster(vertices, faces, threads=1)
    for camera, raster in zip(cameras, before, strict=True):
        after = rasterise(culled, camera)
        assert np.array_equal(after.covered, raster.covered)
        assert np.allclose(after.depth[after.covered], raster.depth[raster.covered])


def test_culling_the_sample_changes_under_a_thousandth_of_heldout_pixels():
    """The bundled sample's own mesh, its orbit cameras, every 8th view held out."""
    scene = build_scene(0)
    cameras = orbit_cameras(24, 240, 180, 0)
    train, test = holdout_split(len(cameras), 8)
    caster = RayCaster(scene.vertices, scene.faces)
    seen = seen_mask(len(scene.faces), (rasterise(caster, cameras[i]).seen_faces() for i in train))
    vertices, faces, _ = cull(scene.vertices, scene.faces, dilate(scene.faces, seen, 1))
    assert 0.2 < 1 - len(faces) / len(scene.faces) < 0.6  # undersides, backs, the ground's base
    culled = RayCaster(vertices, faces)
    changed = 0
    for i in test:
        before, after = rasterise(caster, cameras[i]), rasterise(culled, cameras[i])
        both = before.covered & after.covered
        moved = np.abs(before.depth[both] - after.depth[both]) > 1e-4 * before.depth[both]
        changed += np.sum(before.covered != after.covered) + np.sum(moved)
    assert changed / (len(test) * 240 * 180) < 1e-3

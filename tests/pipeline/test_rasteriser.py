import numpy as np
import trimesh

from pipeline.cameras import Camera, look_at
from pipeline.rasteriser import depth_maps, interpolate, rasterise, rasterise_views
from pipeline.raycast import RayCaster
from pipeline.rays import image_uv, project


def _camera(eye=(0.0, -3.0, 0.5), width=64, height=48) -> Camera:
    return Camera(60.0, 60.0, width / 2, height / 2, width, height, look_at(eye, (0, 0, 0)))


def _inside_2d(uv: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Brute force: pixel centres [P, 2] strictly inside the image-space triangle [3, 2]."""
    signs = []
    for k in range(3):
        a, b = corners[k], corners[(k + 1) % 3]
        signs.append((b[0] - a[0]) * (uv[:, 1] - a[1]) - (b[1] - a[1]) * (uv[:, 0] - a[0]))
    signs = np.stack(signs, axis=1)
    return np.all(signs > 1e-3, axis=1) | np.all(signs < -1e-3, axis=1)


def test_coverage_depth_and_barycentrics_of_one_triangle_match_projection():
    camera = _camera()
    vertices = np.array([[-0.8, 0.2, -0.5], [0.9, -0.3, -0.4], [0.1, 0.4, 0.8]])
    faces = np.array([[0, 1, 2]])
    raster = rasterise(RayCaster(vertices, faces, threads=1), camera)
    uv = image_uv(camera.width, camera.height).reshape(-1, 2)
    corners, _ = project(camera, vertices)
    inside = _inside_2d(uv, corners)
    covered = raster.covered.ravel()
    assert inside.sum() > 100
    assert np.all(covered[inside])  # every pixel centre clearly inside is covered ...
    near_edge = _edge_distance(uv, corners) < 1e-2
    assert not np.any(covered[~inside & ~near_edge])  # ... and none clearly outside
    # The hit point the barycentrics name projects back to the pixel centre, at that depth.
    points = interpolate(raster, faces, vertices.astype(np.float32)).reshape(-1, 3)[covered]
    back, depth = project(camera, points.astype(np.float64))
    assert np.allclose(back, uv[covered], atol=1e-3)
    assert np.allclose(depth, raster.depth.ravel()[covered], rtol=1e-5)
    assert np.allclose(raster.barycentric.reshape(-1, 3)[covered].sum(axis=1), 1.0, atol=1e-6)
    assert np.all(np.isinf(raster.depth.ravel()[~covered]))
    assert np.all(raster.face_id.ravel()[~covered] == -1)


def _edge_distance(uv: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """Distance in pixels of each pixel centre to the nearest triangle edge line."""
    distances = []
    for k in range(3):
        a, b = corners[k], corners[(k + 1) % 3]
        n = np.array([b[1] - a[1], a[0] - b[0]]) / np.linalg.norm(b - a)
        distances.append(np.abs((uv - a) @ n))
    return np.min(distances, axis=0)


def test_nearer_face_wins_and_seen_faces_lists_each_once():
    camera = _camera(eye=(0.0, -3.0, 0.0))
    far = trimesh.creation.box(extents=(2.0, 0.1, 2.0))
    near = trimesh.creation.box(extents=(0.5, 0.1, 0.5))
    near.apply_translation((0.0, -1.0, 0.0))
    mesh = trimesh.util.concatenate([far, near])
    raster = rasterise(RayCaster(mesh.vertices, mesh.faces, threads=1), camera)
    centre = raster.face_id[camera.height // 2, camera.width // 2]
    assert centre >= len(far.faces)  # the small box in front covers the centre
    assert raster.depth[camera.height // 2, camera.width // 2] < 2.1
    seen = raster.seen_faces()
    assert np.array_equal(seen, np.unique(raster.face_id[raster.face_id >= 0]))
    assert set(seen) >= {centre}


def test_views_and_depth_maps_agree_with_single_rasters():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    cameras = [_camera(eye=e) for e in ((0, -3, 0.5), (3, 0, 0.2), (0, 3, -0.5))]
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    expected = [rasterise(caster, c) for c in cameras]
    got = list(rasterise_views(mesh.vertices, mesh.faces, cameras, threads=1))
    for a, b in zip(expected, got, strict=True):
        assert np.array_equal(a.face_id, b.face_id) and np.array_equal(a.depth, b.depth)
    depths = depth_maps(mesh.vertices, mesh.faces, cameras)
    assert depths.shape == (3, 48, 64)
    assert np.array_equal(depths[1], expected[1].depth)
    # a sphere of radius 0.7 seen from 3 away: the nearest depth is about 3 - 0.7
    assert 2.2 < np.min(depths) < 2.4

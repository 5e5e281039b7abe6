import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.cameras import Camera, look_at
from pipeline.colmap_model import read_model
from pipeline.errors import InputError
from pipeline.nerf_transforms import read_transforms
from pipeline.raycast import RayCaster
from pipeline.rays import image_uv, pixel_rays, project, stack_cameras, subpixel_offsets
from pipeline.sample_scene import (
    ELEVATION_DEG,
    LOOK_AT,
    ORBIT_RADIUS,
    build_scene,
    orbit_cameras,
    render_view,
    write_sample,
)

SIZE = dict(width=160, height=120)


@pytest.fixture(scope="module")
def sample(tmp_path_factory):
    out = tmp_path_factory.mktemp("sample")
    calls = []
    summary = write_sample(out, seed=0, views=4, **SIZE, progress=lambda *a: calls.append(a))
    return out, summary, calls


@pytest.fixture(scope="module")
def scene():
    return build_scene(0)


def test_writes_every_output(sample):
    out, summary, calls = sample
    names = sorted(p.name for p in (out / "images").iterdir())
    assert names == [f"view_{k:03d}.jpg" for k in range(4)]
    assert calls == [(k, 4) for k in range(1, 5)]
    for name in ("transforms.json", "mesh.ply", "thin_faces.npy", "scene.json"):
        assert (out / name).is_file()
    with Image.open(summary.image_paths[0]) as im:
        assert im.format == "JPEG" and im.size == (160, 120)
    meta = json.loads((out / "scene.json").read_text())
    assert meta["views"] == 4 and meta["thin_faces"] == summary.thin_faces
    assert meta["orbit_radius"] == ORBIT_RADIUS and len(meta["parts"]) > 10


def test_same_seed_same_bytes_other_seed_differs(sample, tmp_path):
    out, _, _ = sample
    write_sample(tmp_path / "again", seed=0, views=4, **SIZE)
    write_sample(tmp_path / "other", seed=1, views=4, **SIZE)
    for k in range(4):
        first = (out / "images" / f"view_{k:03d}.jpg").read_bytes()
        assert (tmp_path / "again" / "images" / f"view_{k:03d}.jpg").read_bytes() == first
        assert (tmp_path / "other" / "images" / f"view_{k:03d}.jpg").read_bytes() != first


def test_transforms_round_trip(sample):
    out, summary, _ = sample
    frames = read_transforms(out / "transforms.json")
    assert [f.image_path for f in frames] == [p.resolve() for p in summary.image_paths]
    for frame, camera in zip(frames, summary.cameras, strict=True):
        got = frame.camera
        assert (got.width, got.height) == (camera.width, camera.height)
        np.testing.assert_allclose(
            [got.fx, got.fy, got.cx, got.cy],
            [camera.fx, camera.fy, camera.cx, camera.cy],
            rtol=1e-12,
        )
        np.testing.assert_allclose(got.c2w, camera.c2w, atol=1e-12)


def test_colmap_model_round_trip(sample):
    out, summary, _ = sample
    model = read_model(out / "sparse" / "0")
    assert model.names == [p.name for p in summary.image_paths]
    for got, camera in zip(model.cameras, summary.cameras, strict=True):
        np.testing.assert_allclose(got.centre, camera.centre, atol=1e-6)
        np.testing.assert_allclose(got.rotation, camera.rotation, atol=1e-6)


def test_mesh_and_thin_faces(sample, scene):
    out, summary, _ = sample
    thin = np.load(out / "thin_faces.npy")
    assert thin.dtype == np.int64 and 0 < len(thin) < summary.faces
    np.testing.assert_array_equal(thin, scene.thin_faces)
    mesh = trimesh.load(out / "mesh.ply", process=False)
    assert len(mesh.faces) == summary.faces == len(scene.faces)
    np.testing.assert_allclose(mesh.vertices, scene.vertices, atol=1e-6)  # PLY stores float32
    names = {p.name for p in scene.parts if p.thin}
    assert any(n.startswith("rod") for n in names) and any(n.startswith("wire") for n in names)


def test_parts_are_closed_and_solids_near_origin(scene):
    for part in scene.parts:
        faces = scene.faces[part.start : part.stop]
        mesh = trimesh.Trimesh(scene.vertices, faces, process=False)
        mesh.remove_unreferenced_vertices()
        assert mesh.is_watertight, part.name
    not_ground = np.unique(scene.faces[scene.parts[1].start :])
    assert np.linalg.norm(scene.vertices[not_ground, :2], axis=1).max() < 1.3
    assert scene.vertices[:, 2].min() >= -0.1 and scene.bounds[1, 2] < 1.0


def test_orbit_cameras_see_the_scene():
    cameras = orbit_cameras(48, 480, 360, seed=0)
    centres = np.stack([c.centre for c in cameras])
    np.testing.assert_allclose(np.linalg.norm(centres, axis=1), ORBIT_RADIUS)
    elevation = np.degrees(np.arcsin(centres[:, 2] / ORBIT_RADIUS))
    assert ELEVATION_DEG[0] - 1e-9 <= elevation.min() < ELEVATION_DEG[0] + 1
    assert ELEVATION_DEG[1] - 1 < elevation.max() <= ELEVATION_DEG[1] + 1e-9
    for camera in cameras:
        uv, depth = project(camera, np.array([[0.0, 0.0, 0.0], LOOK_AT]))
        assert (depth > 0).all()
        assert ((uv >= 0) & (uv <= [camera.width, camera.height])).all()
        np.testing.assert_allclose(uv[1], [camera.cx, camera.cy], atol=1e-9)


def test_finest_wire_is_thinner_than_a_pixel_from_every_camera(scene):
    cameras = orbit_cameras(48, 480, 360, seed=0)
    finest = min((p for p in scene.parts if p.radius), key=lambda p: p.radius)
    ids = np.unique(scene.faces[finest.start : finest.stop])
    for camera in cameras:
        nearest = np.linalg.norm(scene.vertices[ids] - camera.centre, axis=1).min()
        assert 2 * camera.fx * finest.radius / nearest < 1.0  # diameter in pixels


def test_finest_wire_only_partly_covers_pixels(scene):
    """Cast 4 x 4 sub-rays per pixel around the finest wire: it never fills a whole pixel."""
    camera = orbit_cameras(48, 480, 360, seed=0)[0]
    finest = min((p for p in scene.parts if p.radius), key=lambda p: p.radius)
    corners, _ = project(camera, scene.vertices[scene.faces[finest.start : finest.stop].ravel()])
    lo, hi = np.floor(corners.min(axis=0)).astype(int), np.ceil(corners.max(axis=0)).astype(int)
    uv = image_uv(camera.width, camera.height, subpixel_offsets(16))
    uv = uv[max(lo[1], 0) : hi[1], max(lo[0], 0) : hi[0]]  # [h, w, 16, 2]
    intrinsics, c2w = stack_cameras([camera])
    origins, dirs = pixel_rays(intrinsics[0], c2w[0], uv)
    hits = RayCaster(scene.vertices, scene.faces).cast(origins.reshape(-1, 3), dirs.reshape(-1, 3))
    on_wire = (hits.face_id >= finest.start) & (hits.face_id < finest.stop)
    coverage = on_wire.reshape(uv.shape[:3]).mean(axis=2)
    assert (coverage > 0).sum() > 10  # it is seen...
    assert coverage.max() < 1.0  # ...but never fills a pixel


def test_images_are_textured(sample):
    out, summary, _ = sample
    for path in summary.image_paths:
        gray = np.asarray(Image.open(path).convert("L"), dtype=np.float64)
        gradient = np.abs(np.diff(gray, axis=0)).mean() + np.abs(np.diff(gray, axis=1)).mean()
        assert gradient > 12.0, path.name  # grey levels per pixel step; SIFT needs plenty
        assert gray.std() > 20.0, path.name


@pytest.mark.parametrize("bad", [dict(views=0), dict(width=4), dict(supersample=0)])
def test_bad_arguments_are_input_errors(tmp_path, bad):
    with pytest.raises(InputError):
        write_sample(tmp_path, **{**dict(views=1, **SIZE), **bad})


def test_renders_views_of_only_sky_or_only_ground(scene):
    caster = RayCaster(scene.vertices, scene.faces)
    up = Camera(40.0, 40.0, 8.0, 8.0, 16, 16, look_at([0, 0, 5], [0, 0, 10], [0, 1, 0]))
    down = Camera(40.0, 40.0, 8.0, 8.0, 16, 16, look_at([1.5, 1.5, 1], [1.5, 1.5, 0], [0, 1, 0]))
    sky, ground = render_view(scene, caster, up), render_view(scene, caster, down)
    assert sky.shape == ground.shape == (16, 16, 3) and sky.dtype == np.uint8
    assert sky[..., 2].mean() > sky[..., 0].mean()  # blue above
    assert ground.std() > 10  # textured below

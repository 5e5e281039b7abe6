"""Datasets: one type from a transforms.json or a COLMAP model, normalised, with a split."""

import numpy as np
import pytest
from PIL import Image

from pipeline.cameras import Camera, look_at
from pipeline.colmap_model import read_model, write_text_model
from pipeline.config import DataConfig
from pipeline.dataset import holdout_split, load_colmap, load_dataset, load_transforms
from pipeline.errors import InputError
from pipeline.nerf_transforms import read_transforms, write_transforms
from pipeline.scene_normalization import focus_point


def orbit_cameras(count=10, width=64, height=48) -> list[Camera]:
    cams = []
    for k in range(count):
        angle = 2 * np.pi * k / count
        eye = [3 * np.cos(angle) + 1.0, 3 * np.sin(angle), 1.5 + 0.2 * np.sin(3 * angle)]
        cams.append(Camera(60.0, 61.0, 32.5, 23.5, width, height, look_at(eye, [1.0, 0, 0])))
    return cams


def write_images(folder, names, size=(64, 48), alpha=False):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for name in names:
        channels = 4 if alpha else 3
        pixels = rng.integers(0, 255, size=(size[1], size[0], channels), dtype=np.uint8)
        if alpha:
            pixels[:, : size[0] // 2, 3] = 0  # left half fully transparent
        Image.fromarray(pixels).save(folder / name)


def test_holdout_split_every_eighth():
    train, test = holdout_split(20, 8)
    np.testing.assert_array_equal(test, [0, 8, 16])
    assert len(train) == 17 and not set(train) & set(test)
    train, test = holdout_split(5, 0)
    assert len(train) == 5 and len(test) == 0


def test_transforms_roundtrip_and_rgba_background(tmp_path):
    cams = orbit_cameras()
    names = [f"images/v{k}.png" for k in range(len(cams))]
    write_images(tmp_path / "images", [n.split("/")[1] for n in names], alpha=True)
    write_transforms(tmp_path / "transforms.json", cams, names)
    for frame, cam in zip(read_transforms(tmp_path / "transforms.json"), cams, strict=True):
        np.testing.assert_allclose(frame.camera.c2w, cam.c2w, atol=1e-12)
        assert frame.camera.fx == cam.fx and frame.camera.cy == cam.cy
    for background, value in (("white", 1.0), ("black", 0.0)):
        data = load_dataset(tmp_path, DataConfig(background=background, holdout_every=4))
        assert np.all(data.images[0][:, :32] == value)
        assert data.images[0].dtype == np.float32 and data.images[0].shape == (48, 64, 3)
    np.testing.assert_array_equal(data.test, [0, 4, 8])
    # normalised: the cameras' focus is the origin, and the transform maps back to the input.
    np.testing.assert_allclose(focus_point(data.cameras), 0.0, atol=1e-9)
    np.testing.assert_allclose(data.transform.to_world(data.cameras[2].centre), cams[2].centre)


def test_downscale_scales_images_and_intrinsics(tmp_path):
    cams = orbit_cameras()
    names = [f"v{k}.png" for k in range(len(cams))]
    write_images(tmp_path, names)
    write_transforms(tmp_path / "transforms.json", cams, names)
    data = load_transforms(tmp_path / "transforms.json", DataConfig(downscale=2.0))
    assert data.images[0].shape == (24, 32, 3)
    assert (data.cameras[0].width, data.cameras[0].fx) == (32, 30.0)


def test_points_given_with_transforms_shape_the_normalisation_as_a_models_do(tmp_path):
    """Sparse points handed in with a transforms.json are normalised with the cameras, and
    scale the scene as the same points in a COLMAP model would."""
    cams = orbit_cameras()
    names = [f"v{k:02d}.jpg" for k in range(len(cams))]
    write_images(tmp_path / "images", names)
    write_transforms(tmp_path / "images" / "transforms.json", cams, names)
    points = np.random.default_rng(2).normal(scale=2.0, size=(200, 3)) + [1.0, 0.0, 0.0]
    write_text_model(tmp_path / "sparse", cams, names, points)
    given = load_transforms(tmp_path / "images" / "transforms.json", points=points)
    model = load_colmap(tmp_path / "sparse", tmp_path / "images")
    plain = load_transforms(tmp_path / "images" / "transforms.json")
    assert plain.points is None and given.transform.scale != plain.transform.scale
    np.testing.assert_allclose(given.transform.scale, model.transform.scale, rtol=1e-6)
    np.testing.assert_allclose(given.points, model.points, atol=1e-6)
    np.testing.assert_allclose(given.transform.to_world(given.points), points, atol=1e-9)


def test_colmap_text_model_roundtrip(tmp_path):
    cams = orbit_cameras()
    names = [f"v{k:02d}.jpg" for k in range(len(cams))]
    points = np.random.default_rng(1).normal(size=(30, 3))
    write_text_model(tmp_path / "sparse", cams, names, points)
    model = read_model(tmp_path / "sparse")
    assert model.names == names
    for got, cam in zip(model.cameras, cams, strict=True):
        np.testing.assert_allclose(got.c2w, cam.c2w, atol=1e-9)
        assert (got.fx, got.fy, got.cx, got.cy) == (cam.fx, cam.fy, cam.cx, cam.cy)
    np.testing.assert_allclose(model.points, points, atol=1e-6)
    write_images(tmp_path / "images", names)
    data = load_dataset(tmp_path)
    assert len(data) == 10 and data.points is not None and data.points.shape == (30, 3)
    np.testing.assert_allclose(data.transform.to_world(data.points), points, atol=1e-6)


def test_colmap_model_with_missing_images(tmp_path):
    cams = orbit_cameras(4)
    write_text_model(tmp_path / "sparse", cams, [f"v{k}.jpg" for k in range(4)])
    (tmp_path / "images").mkdir()
    with pytest.raises(InputError, match="missing"):
        load_colmap(tmp_path / "sparse", tmp_path / "images")


def test_bare_photo_folder_says_to_run_poses(tmp_path):
    write_images(tmp_path, ["a.jpg", "b.jpg"])
    with pytest.raises(InputError, match="kiln poses"):
        load_dataset(tmp_path)


@pytest.mark.datasets
def test_lego_loads_composited_at_200(lego_dir):
    data = load_dataset(lego_dir, DataConfig(downscale=4.0))
    assert len(data) == 100 and len(data.test) == 13
    assert data.images[0].shape == (200, 200, 3)
    assert data.images[0][0, 0].tolist() == [1.0, 1.0, 1.0]  # transparent corner on white
    # lego's cameras orbit its centre at about 4.03 units: the normalised radius is fixed by
    # the field of view (the ball every camera sees whole has radius 1).
    radii = [np.linalg.norm(c.centre) for c in data.cameras]
    assert np.ptp(radii) < 1e-3 and 2.0 < np.mean(radii) < 4.0

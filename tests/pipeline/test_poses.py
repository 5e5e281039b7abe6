"""The poses stage on real data: NeRF-synthetic lego (KILN_DATASETS) at 400 x 400; sparse
points for given cameras on the bundled sample."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.cameras import Camera, look_at
from pipeline.colmap_model import read_model
from pipeline.config import IngestConfig, PosesConfig
from pipeline.ingest import ingest_photos
from pipeline.mesh_distance import point_to_mesh
from pipeline.nerf_transforms import read_transforms
from pipeline.pose_alignment import compare_to_reference, read_reference_cameras
from pipeline.poses import estimate_poses, points_for_given_cameras


@pytest.mark.datasets
def test_lego_registers_and_matches_ground_truth(lego_dir, tmp_path):
    ingest_photos(lego_dir / "train", tmp_path / "input", IngestConfig(max_image_size=400))
    result = estimate_poses(tmp_path / "input", tmp_path, PosesConfig(), num_threads=2)
    assert len(result.registered) >= 95
    model = read_model(tmp_path / "sparse")
    pairs = zip(model.names, model.cameras, strict=True)
    estimated = {name.rsplit(".", 1)[0]: cam for name, cam in pairs}
    truth = read_reference_cameras(lego_dir / "transforms_train.json")
    errors = compare_to_reference(estimated, truth)
    assert errors["mean_centre_error_percent"] < 1.0
    summary = json.loads((tmp_path / "poses.json").read_text())
    assert summary["num_registered"] == len(result.registered)
    assert summary["mean_reprojection_error"] < 1.5


@pytest.fixture(scope="module")
def small_sample(tmp_path_factory):
    from pipeline.sample_scene import write_sample

    return write_sample(tmp_path_factory.mktemp("sample"), views=24, width=320, height=240)


def given_cameras(transforms_path):
    folder = transforms_path.parent.resolve()
    frames = read_transforms(transforms_path)
    return {str(f.image_path.relative_to(folder)): f.camera for f in frames}


def test_points_for_given_cameras_lie_on_the_true_surface(small_sample, tmp_path):
    """SfM's points, carried into the given (true) cameras' frame, lie on the true mesh."""
    out = small_sample.out_dir
    cameras = given_cameras(out / "transforms.json")
    found = points_for_given_cameras(out, cameras, tmp_path / "sfm", PosesConfig(), num_threads=2)
    assert found.registered == len(cameras) and found.residual < 0.005, found.note
    assert len(found.points) > 500 and "sparse points" in found.note
    mesh = trimesh.load(out / "mesh.ply", process=False)
    distance = point_to_mesh(found.points, np.asarray(mesh.vertices), np.asarray(mesh.faces))
    scale = json.loads((out / "scene.json").read_text())["orbit_radius"]
    assert np.median(distance) < 0.002 * scale and np.mean(distance < 0.02 * scale) > 0.95


def test_given_cameras_that_sfm_cannot_register_get_no_points_and_a_reason(tmp_path):
    rng = np.random.default_rng(0)
    cameras = {}
    for k in range(4):
        name = f"noise_{k}.jpg"
        pixels = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(tmp_path / name)
        cameras[name] = Camera(64, 64, 32, 24, 64, 48, look_at([3.0, k, 1.0], [0, 0, 0]))
    found = points_for_given_cameras(tmp_path, cameras, tmp_path / "sfm", PosesConfig())
    assert found.points.shape == (0, 3) and "no sparse points" in found.note

"""The poses stage on real data: NeRF-synthetic lego (KILN_DATASETS) at 400 x 400."""

import json

import pytest

from pipeline.colmap_model import read_model
from pipeline.config import IngestConfig, PosesConfig
from pipeline.ingest import ingest_photos
from pipeline.pose_alignment import compare_to_reference, read_reference_cameras
from pipeline.poses import estimate_poses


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

"""The poses stage for a NeRF dataset of an unbounded scene: its given cameras stay, and SfM's
sparse points, aligned to them, reach the field (on a real local Ray)."""

import json
from pathlib import Path

import numpy as np
import pytest
import ray
import trimesh

from pipeline.config import resolve
from pipeline.mesh_distance import point_to_mesh
from tests.workers.test_job_driver import start_local_ray, write_sphere_dataset
from workers.directory_store import DirectoryStore
from workers.job_driver import run_job, upload_source
from workers.stage_graph import METHODS
from workers.stages.field import load_job_dataset

POSES = METHODS["bakedsdf"][:2]  # ingest, poses


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    start_local_ray()
    yield
    ray.shutdown()


def test_an_unbounded_nerf_dataset_gets_points_in_its_cameras_frame(tmp_path):
    from pipeline.sample_scene import write_sample

    sample = write_sample(tmp_path / "sample", views=24, width=320, height=240)
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "given", sample.out_dir)
    config = resolve("tiny")
    result = run_job(store.url, "given", config, stages=POSES)
    assert result.status == "succeeded", result.error
    poses = result.figures["poses"]
    assert poses["source"] == "transforms.json" and poses["num_registered"] == 24
    assert poses["points_registered"] >= 12 and poses["num_points"] > 300, poses["note"]
    assert (store.root / "jobs" / "given" / "poses" / "points.npy").is_file()
    dataset, background = load_job_dataset(store, "given", config, tmp_path / "load")
    assert background is None and dataset.points.shape == (poses["num_points"], 3)
    # Back in the transforms' (the true) frame, the points lie on the true surface.
    world = dataset.transform.to_world(dataset.points)
    mesh = trimesh.load(sample.out_dir / "mesh.ply", process=False)
    distance = point_to_mesh(world, np.asarray(mesh.vertices), np.asarray(mesh.faces))
    scale = json.loads((sample.out_dir / "scene.json").read_text())["orbit_radius"]
    assert np.median(distance) < 0.003 * scale


def test_a_masked_nerf_dataset_gets_no_points(tmp_path):
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "masked", write_sphere_dataset(tmp_path / "sphere"))
    result = run_job(store.url, "masked", resolve("tiny"), stages=POSES)
    assert result.status == "succeeded", result.error
    assert "masked (alpha)" in result.figures["poses"]["note"]
    assert not (Path(store.root) / "jobs" / "masked" / "poses" / "points.npy").exists()

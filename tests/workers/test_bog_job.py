"""The job driver on a real local Ray: a tiny BOG job end to end on the driver test's sphere.
Ingest and poses run first on their own, so the whole job finds them complete and runs BOG's
own stages: the proposal field, the opacity grid, its surface depths fused into a mesh,
decimation and culling, the triplane + voxel appearance, export and evaluation. A module of
its own, so that `make test`'s processes run it beside the BakedSDF job."""

import json

import numpy as np
import pytest
import ray

from pipeline.config import apply_overrides, resolve
from pipeline.dataset import load_dataset
from pipeline.gltf_export import decode_glb
from pipeline.scene_normalization import SceneTransform
from pipeline.sdf_training import psnr
from pipeline.textured_asset import TexturedAsset
from tests.gltf_validator import validate_or_skip
from tests.workers.test_job_driver import SETTINGS, start_local_ray, statuses, write_sphere_dataset
from workers.directory_store import DirectoryStore
from workers.job_driver import run_job, upload_source
from workers.stage_graph import METHODS

JOB = "sphere"


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    start_local_ray()
    yield
    ray.shutdown()


def job_file(store, relative):
    return store.root / "jobs" / JOB / relative


# BOG's every stage, small enough for a test (the views are 40 x 40 pixels): each pixel is 16
# sub-rays in training; the fused grid is 128^3 in contracted space, the volume textures 64^2
# and 16^3.
BOG_SETTINGS = {
    "method": "bog",
    "proposal": {"steps": 120, "batch_rays": 256, "checkpoint_every": 60, "log_every": 60},
    "opacity_field": {
        "steps": 150,
        "batch_rays": 32,
        "checkpoint_every": 75,
        "log_every": 75,
        "eval_subrays": 1,
    },
    "fusion": {"resolution": 128, "views_per_task": 6},
    "appearance": {"triplane_resolution": 64, "voxel_resolution": 16},
}
BOG_STAGES = ("proposal", "field", "grid", "mesh", "simplify", "appearance", "export", "evaluate")


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """{"store", "config", "dataset"} with ingest and poses run (what the BOG job reuses)."""
    root = tmp_path_factory.mktemp("bog")
    dataset = write_sphere_dataset(root / "sphere")
    store = DirectoryStore(root / "store")
    config = apply_overrides(resolve("tiny", assignments=SETTINGS), BOG_SETTINGS)
    upload_source(store, JOB, dataset)
    first = run_job(store.url, JOB, config, stages=METHODS["bog"][:2])
    assert first.status == "succeeded", first.error
    return {"store": store, "config": config, "dataset": dataset}


@pytest.fixture(scope="module")
def bog(job):
    return job["config"], run_job(job["store"].url, JOB, job["config"])


def test_bog_runs_every_stage_to_a_textured_scene(job, bog):
    """Ingest and poses are reused; the proposal stage, the opacity grid, its fused surface,
    decimation and culling, the triplane + voxel appearance, export and evaluation run."""
    config, result = bog
    assert result.status == "succeeded" and result.error is None, result.error
    status = statuses(result)
    assert status["ingest"] == status["poses"] == "cached"
    assert all(status[stage] == "ran" for stage in BOG_STAGES), status
    assert result.not_built == () and result.not_produced == ()
    figures = result.figures
    field = figures["field"]
    assert 0.0 <= field["undecided_weight_share"] <= 1.0 and 0.0 <= field["faint_weight_share"]
    assert field["undecided_weight_share"] + field["faint_weight_share"] <= 1.0 + 1e-6
    # Each training view's surface: the sphere covers 12.6 % of the pixels.
    grid = figures["grid"]
    assert grid["views"] == figures["field"]["train_views"]
    assert 0.04 < grid["surface_share"] < 0.2, grid
    assert figures["mesh"]["faces"] > 200 and figures["mesh"]["voxels_observed"] > 0
    assert figures["simplify"]["faces_decimated"] < figures["mesh"]["faces"]
    assert figures["appearance"]["model"] == "triplane"
    # Both fields beat a constant grey image on the held-out view, and so does the export.
    dataset = load_dataset(job["dataset"], config.data)
    grey = np.mean(
        [psnr(np.full_like(dataset.images[i], 0.5), dataset.images[i]) for i in dataset.test]
    )
    assert figures["proposal"]["heldout_psnr"] > grey + 3.0
    assert figures["field"]["heldout_psnr"] > grey + 3.0
    assert figures["evaluate"]["mesh_8bit_psnr"] > grey + 3.0
    assert abs(figures["evaluate"]["quantisation_cost_db"]) < 0.5
    timings = {row["stage"]: row for row in result.timings["stages"]}
    assert all(timings[stage]["wall_s"] > 0 for stage in BOG_STAGES)


def test_bog_fuses_the_photographed_sphere(job, bog):
    store = job["store"]
    with np.load(job_file(store, "mesh/mesh.npz")) as mesh:
        vertices = mesh["vertices"]
    transform = SceneTransform.from_dict(
        json.loads(job_file(store, "field/field.json").read_text())["transform"]
    )
    radius = np.linalg.norm(transform.to_world(vertices), axis=1)
    voxel = 4.0 / BOG_SETTINGS["fusion"]["resolution"] / transform.scale
    # 150 steps of a 40 x 40-pixel opacity grid, not yet binary: its median-depth surface lies
    # about two voxels inside the sphere (measured: radius 0.34 / 0.43 / 0.51 at the 10th /
    # 50th / 90th percentile), with a few floaters outside.
    assert abs(np.median(radius) - 0.5) < 3 * voxel, np.percentile(radius, [10, 50, 90])
    assert np.mean(np.abs(radius - 0.5) < 3 * voxel) > 0.6, np.percentile(radius, [10, 50, 90])


def test_bog_exports_a_textured_glb_that_validates(job, bog):
    store = job["store"]
    glb = job_file(store, "export/scene.glb")
    report = validate_or_skip(glb)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0
    asset = decode_glb(glb.read_bytes())
    assert isinstance(asset, TexturedAsset)
    assert asset.planes.shape == (3, 64, 64, 24) and asset.voxels.shape == (16, 16, 16, 24)
    assert len(asset.faces) == bog[1].figures["simplify"]["faces"]
    assert len(asset.extras["cameras"]) == bog[1].figures["field"]["train_views"]

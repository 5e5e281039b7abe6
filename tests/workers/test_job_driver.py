"""The job driver on a real local Ray: a tiny BakedSDF job end to end, resume, failures, retries.

The end-to-end job trains on a small masked sphere (RGBA images and a transforms.json), whose
field learns quickly enough at `tiny` for held-out PSNR to mean something. Its field stage is
interrupted once by a TransientError after its first checkpoint: Ray retries the task, and the
retry resumes from that checkpoint.
"""

import functools
import gzip
import hashlib
import json
import math
import os
import shutil
import sys
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pytest
import ray
import ray.cloudpickle
from PIL import Image

from pipeline import vertex_hash_grid
from pipeline.cameras import Camera, look_at
from pipeline.checkpoints import from_bytes
from pipeline.config import resolve
from pipeline.dataset import load_dataset
from pipeline.errors import TransientError
from pipeline.field_training import grid_spec
from pipeline.gltf_export import decode_glb
from pipeline.nerf_transforms import write_transforms
from pipeline.rasteriser import rasterise_views
from pipeline.rays import camera_rays
from pipeline.reference_renderer import render_views
from pipeline.scene_normalization import SceneTransform
from pipeline.sdf_training import psnr
from tests.gltf_validator import validate_or_skip
from workers import stage_manifest
from workers.directory_store import DirectoryStore
from workers.headless_chromium import Chromium
from workers.job_driver import run_job, upload_source
from workers.stage_graph import METHODS
from workers.stages import appearance, field
from workers.stages import mesh as mesh_stage
from workers.stages.base import Stage
from workers.stages.evaluate import ROWS as EVALUATION_ROWS
from workers.viewer_driver import ViewerPage, serve_folder

# Ray workers cannot import this test module: send its functions by value.
ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])

JOB = "sphere"
BUILT = (
    "ingest",
    "poses",
    "field",
    "grid",
    "mesh",
    "simplify",
    "appearance",
    "export",
    "evaluate",
)
NOT_BUILT: tuple[str, ...] = ()
# On `tiny`; tests/services/test_cli_reconstruct.py uses the same, so the two share compilations.
SETTINGS = [
    "data.downscale=1",
    "data.holdout_every=12",  # view 0 held out
    "field.steps=150",
    "field.batch_rays=256",
    "field.checkpoint_every=50",
    "field.log_every=50",
    "mesh.resolution=97",
    "mesh.block_cells=32",
    "mesh.visibility_stride=2",
    "simplify.ratio=0.5",
    "simplify.cull=true",
    "appearance.steps=200",
    "appearance.batch_pixels=1024",
    "appearance.log_every=100",
]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    start_local_ray()
    yield
    ray.shutdown()


def start_local_ray() -> None:
    """Ray on 2 CPUs. Its workers inherit the run's JAX compilation cache (tests/conftest.py):
    a retried field task, and other modules' fields at these settings, reuse compilations."""
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)


def write_sphere_dataset(folder: Path, views: int = 12, size: int = 40) -> Path:
    """RGBA images of a shaded orange sphere (radius 0.5) on transparency, and their cameras."""
    (folder / "images").mkdir(parents=True)
    cameras = []
    for k in range(views):
        angle = 2 * np.pi * k / views
        eye = [2.5 * np.cos(angle), 2.5 * np.sin(angle), 0.6 + 0.4 * np.sin(3 * angle)]
        camera = Camera(size, size, size / 2, size / 2, size, size, look_at(eye, [0, 0, 0]))
        origins, dirs = camera_rays(camera)
        b = np.sum(origins * dirs, -1)
        disc = b**2 - (np.sum(origins * origins, -1) - 0.25)
        hit = disc > 0
        normal = (origins + (-b - np.sqrt(np.maximum(disc, 0)))[..., None] * dirs) / 0.5
        shade = 0.3 + 0.7 * np.clip(normal @ np.array([0.3, 0.5, 0.8]), 0, 1)
        rgb = shade[..., None] * np.array([0.9, 0.4, 0.2])
        rgba = np.concatenate([rgb, hit[..., None]], axis=-1)
        Image.fromarray(np.round(rgba * 255).astype(np.uint8), "RGBA").save(
            folder / "images" / f"view_{k:02d}.png"
        )
        cameras.append(camera)
    names = [f"images/view_{k:02d}.png" for k in range(views)]
    write_transforms(folder / "transforms.json", cameras, names)
    return folder


def interrupted_once(marker: Path, store, job_id, config, progress):
    """The field stage, failing once with a TransientError at its step-100 report (after the
    step-50 checkpoint, before the step-100 one)."""

    def watch(fraction, message):
        progress(fraction, message)
        if message.startswith("step 100/") and not marker.exists():
            marker.touch()
            raise TransientError("simulated: lost the connection to the store")

    return field.run(store, job_id, config, watch)


def with_stage(method: str, name: str, run) -> tuple[Stage, ...]:
    return tuple(replace(s, run=run) if s.name == name else s for s in METHODS[method])


def statuses(result) -> dict[str, str]:
    return {row["stage"]: row["status"] for row in result.timings["stages"]}


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    root = tmp_path_factory.mktemp("driver")
    dataset = write_sphere_dataset(root / "sphere")
    store = DirectoryStore(root / "store")
    config = resolve("tiny", assignments=SETTINGS)
    upload_source(store, JOB, dataset)
    events = []
    stages = with_stage("bakedsdf", "field", functools.partial(interrupted_once, root / "marker"))
    result = run_job(store.url, JOB, config, events.append, stages=stages)
    return {
        "store": store,
        "config": config,
        "dataset": dataset,
        "result": result,
        "events": events,
    }


def job_file(store, relative) -> Path:
    return store.root / "jobs" / JOB / relative


def test_job_runs_every_stage(job):
    result = job["result"]
    assert result.status == "succeeded" and result.error is None
    assert statuses(result) == dict.fromkeys(BUILT, "ran")
    assert result.not_built == NOT_BUILT and result.not_produced == ()
    assert result.figures["poses"]["source"] == "transforms.json"


def test_the_baked_mesh_is_the_photographed_sphere(job):
    store = job["store"]
    with np.load(job_file(store, "mesh/mesh.npz")) as mesh:
        vertices, faces = mesh["vertices"], mesh["faces"]
    transform = SceneTransform.from_dict(
        json.loads(job_file(store, "field/field.json").read_text())["transform"]
    )
    radius = np.linalg.norm(transform.to_world(vertices), axis=1)
    assert len(faces) > 1000
    assert np.mean(np.abs(radius - 0.5) < 0.05) > 0.9  # the true sphere has radius 0.5
    figures = job["result"].figures
    assert figures["grid"]["points_share_of_dense"] < 0.5  # block-sparse
    assert figures["mesh"]["faces"] == len(faces)
    assert figures["mesh"]["seen_cells"] <= figures["mesh"]["cells_after_growing"]


def test_without_the_visibility_mask_every_evaluated_cell_is_meshed(job, tmp_path):
    """`mesh.visibility_mask=false` (the ablation) reruns the mesh stage on a copy of the
    finished job: it meshes every cell of the evaluated blocks, so its surface holds the masked
    one (the same marching cubes, vertex for vertex) and more cells."""
    store = DirectoryStore(tmp_path / "store")
    shutil.copytree(job["store"].root / "jobs", store.root / "jobs")
    config = job["config"].model_copy(deep=True)
    config = config.model_copy(
        update={"mesh": config.mesh.model_copy(update={"visibility_mask": False})}
    )
    figures = mesh_stage.run(store, JOB, config, lambda fraction, message: None)
    masked = job["result"].figures["mesh"]
    assert figures["seen_cells"] > masked["seen_cells"] and figures["faces"] >= masked["faces"]
    with np.load(job_file(job["store"], "mesh/mesh.npz")) as before:
        with np.load(job_file(store, "mesh/mesh.npz")) as after:
            kept = {tuple(v) for v in after["vertices"].tolist()}
            assert all(tuple(v) in kept for v in before["vertices"].tolist())


def test_the_simplified_mesh_is_decimated_culled_and_ordered(job):
    store = job["store"]
    with np.load(job_file(store, "simplify/mesh.npz")) as mesh:
        vertices, faces = mesh["vertices"], mesh["faces"]
    figures = job["result"].figures["simplify"]
    assert figures["faces_decimated"] == pytest.approx(figures["faces_in"] / 2, rel=0.02)
    assert figures["faces"] == len(faces) == figures["faces_decimated"] - figures["faces_culled"]
    assert 0 <= figures["culled_share"] < 0.5  # cameras all round: most of the sphere is seen
    assert figures["acmr_32"] < figures["acmr_32_before"] and figures["acmr_32"] < 0.8
    assert figures["vertices"] == len(vertices) == len(np.unique(faces))
    assert figures["bytes"] == len(vertices) * 12 + len(faces) * 12


def test_the_exported_scene_validates_and_is_scored_on_the_heldout_view(job):
    store = job["store"]
    glb = job_file(store, "export/scene.glb")
    assert gzip.decompress(job_file(store, "export/scene.glb.gz").read_bytes()) == glb.read_bytes()
    report = validate_or_skip(glb)
    assert report["issues"]["numErrors"] == 0 and report["issues"]["numWarnings"] == 0
    asset = decode_glb(glb.read_bytes())
    simplified = job["result"].figures["simplify"]
    assert len(asset.faces) == simplified["faces"]
    metrics = json.loads(job_file(store, "report/metrics.json").read_text())
    assert metrics["heldout_views"] == 1 and set(metrics["table"]) == set(EVALUATION_ROWS)
    figures = job["result"].figures["evaluate"]
    assert figures["mesh_8bit_psnr"] > figures["field_psnr"] - 6.0
    assert abs(figures["quantisation_cost_db"]) < 0.5
    assert 0.0 <= figures["mesh_8bit_lpips"] < 1.0
    assert job_file(store, "evaluate/images_view_00.png").is_file()


def test_the_export_folder_opens_in_the_viewer(job, chromium_executable):
    """The viewer written beside the scene draws the job's own bake, at a training camera,
    as the reference renderer does, wherever a pixel's coverage is decided (below)."""
    asset = decode_glb(job_file(job["store"], "export/scene.glb").read_bytes())
    cameras = asset.extras["cameras"]
    assert len(cameras) == job["result"].figures["field"]["train_views"]
    camera = Camera.from_dict(cameras[0])
    reference = next(render_views(asset, [camera]))
    folder = job_file(job["store"], "export")
    with (
        serve_folder(folder) as url,
        Chromium(camera.width, camera.height, chromium_executable) as b,
    ):
        viewer = ViewerPage(b, url)
        viewer.set(camera=camera, aa="off")
        drawn = viewer.render(1)
    decided = coverage_is_decided(asset, camera)
    assert decided.mean() > 0.98
    drawn = drawn.astype(np.float32) / 255.0
    # Measured 65-66 dB on the decided pixels of three cameras (34.0-34.6 dB over every pixel,
    # from one undecided pixel each).
    assert psnr(drawn[decided], reference[decided]) >= 45.0


# GL lets a rasteriser snap vertices to 1/16 of a pixel (its minimum of 4 sub-pixel bits).
GL_SUBPIXEL = 1.0 / 16.0


def coverage_is_decided(asset, camera: Camera) -> np.ndarray:
    """[H, W] bool: the pixels whose centre is covered, or not, the same way when it moves by
    GL_SUBPIXEL along either axis. Elsewhere a silhouette edge passes within snapping distance
    of the centre, and a GPU may decide the pixel either way: at 40 x 40 one such pixel (measured:
    an edge 0.006 px from the centre) costs the whole image about 1 dB of PSNR."""
    shifts = [(0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)]
    shifted = [
        replace(camera, cx=camera.cx + du * GL_SUBPIXEL, cy=camera.cy + dv * GL_SUBPIXEL)
        for du, dv in shifts
    ]
    rasters = rasterise_views(asset.vertices, asset.faces.astype(np.int32), shifted)
    covered = [raster.covered for raster in rasters]
    return np.all([c == covered[0] for c in covered], axis=0)


def test_the_hash_grid_parameterisation_fits_the_same_job(job, tmp_path):
    """`appearance.parameterisation=hash_grid` rerun on a copy of the finished job: the grid
    predicts the per-vertex codes, which are stored in the layout export reads, and it fits
    the photos about as well as the per-vertex attributes do."""
    store = DirectoryStore(tmp_path / "store")
    shutil.copytree(job["store"].root / "jobs", store.root / "jobs")
    config = job["config"].model_copy(deep=True)
    appearance_settings = config.appearance.model_copy(
        update={"parameterisation": "hash_grid", "hash_init_steps": 100}
    )
    config = config.model_copy(update={"appearance": appearance_settings})
    figures = appearance.run(store, JOB, config, lambda fraction, message: None)
    per_vertex = job["result"].figures["appearance"]
    assert figures["parameterisation"] == "hash_grid" and figures["devices"] == 1
    assert figures["train_psnr"] > per_vertex["train_psnr"] - 2.0, (figures, per_vertex)
    codes = np.load(job_file(store, "appearance/codes.npz"))
    before = np.load(job_file(job["store"], "appearance/codes.npz"))
    assert {k: codes[k].shape for k in before} == {k: before[k].shape for k in before}
    assert codes["diffuse"].dtype == np.uint8
    spec = grid_spec(config.appearance.hash_grid)
    template = vertex_hash_grid.init_params(
        jax.random.PRNGKey(0), spec, config.appearance.hash_hidden, np.zeros((1, 3)), np.zeros(3)
    )
    step, grid = from_bytes(template, job_file(store, "appearance/hash_grid.npz").read_bytes())
    assert step == config.appearance.steps and grid["grid"].shape == template["grid"].shape


def test_artifact_layout_and_checksums(job):
    store = job["store"]
    for relative in (
        "upload/transforms.json",
        "input/transforms.json",
        "input/images/view_03.png",
        "poses/poses.json",
        "field/params.npz",
        "field/field.json",
        "field/heldout/images_view_00.png",
        "grid/grid.json",
        "grid/visibility.npy",
        "mesh/mesh.npz",
        "mesh/mesh.ply",
        "simplify/mesh.npz",
        "simplify/mesh.ply",
        "appearance/codes.npz",
        "appearance/params.npz",
        "appearance/fit.json",
        "appearance/cameras.json",
        "export/scene.glb",
        "export/scene.glb.gz",
        "export/viewer/index.html",
        "report/metrics.json",
        "report/timings.json",
        "report/log.txt",
        "report/config.json",
    ):
        assert job_file(store, relative).is_file(), relative
    for folder in ("upload", "input", *BUILT[1:]):
        manifest = stage_manifest.read_manifest(store, JOB, folder)
        assert manifest["outputs"], folder
        for key, meta in manifest["outputs"].items():
            data = job_file(store, key).read_bytes()
            assert meta == {"sha256": hashlib.sha256(data).hexdigest(), "size": len(data)}
    assert not store.list(stage_manifest.job_key(JOB, "field/checkpoints/"))  # scratch removed


def test_time_table(job):
    result = job["result"]
    assert stage_manifest.read_manifest(job["store"], JOB, "field")["timings"]["retries"] == 1
    assert (
        job["store"].get_json(stage_manifest.job_key(JOB, "report/timings.json")) == result.timings
    )
    rows = {row["stage"]: row for row in result.timings["stages"]}
    assert list(rows) == [*BUILT, *NOT_BUILT]
    assert math.isclose(sum(rows[s]["share"] for s in BUILT), 1.0)
    for name in BUILT:
        row = rows[name]
        assert row["wall_s"] > 0 and row["cpu_s"] >= 0 and row["gpu_s"] == 0.0
        assert row["peak_rss_bytes"] > 50 << 20
        # grid, mesh, simplify and appearance fan out tasks of their own, counted in their rows
        single = ("ingest", "poses", "field", "export", "evaluate")
        assert row["tasks"] == 1 if name in single else row["tasks"] > 1
    assert rows["field"]["retries"] == 1 and rows["ingest"]["retries"] == 0
    assert rows["field"]["reference_hours"] == pytest.approx(9.5)
    assert rows["mesh"]["reference_hours"] == 20.7
    assert rows["simplify"]["reference_hours"] == 3.7
    assert rows["appearance"]["reference_hours"] == 26.2
    assert rows["poses"]["note"].startswith("cameras from transforms.json; masked (alpha)")
    assert result.timings["total"]["reference_hours"] == 60.1


def test_heldout_psnr_beats_a_constant_grey_image(job):
    figures = job["result"].figures["field"]
    dataset = load_dataset(job["dataset"], job["config"].data)
    grey = np.mean(
        [psnr(np.full_like(dataset.images[i], 0.5), dataset.images[i]) for i in dataset.test]
    )
    assert figures["heldout_views"] == 1 and math.isfinite(figures["heldout_psnr"])
    assert figures["heldout_psnr"] > grey + 6.0, (figures["heldout_psnr"], grey)


def test_transient_error_is_retried_and_the_field_resumes_from_its_checkpoint(job):
    assert job["result"].figures["field"]["resumed_from"] == 50
    log = job_file(job["store"], "report/log.txt").read_text()
    assert "attempt 2 (retry)" in log and "simulated: lost the connection" not in log


def test_progress_reaches_the_caller(job):
    field_events = [e for e in job["events"] if e.stage == "field"]
    fractions = [e.fraction for e in field_events if e.status == "running"]
    assert any(0 < f < 1 for f in fractions) and field_events[-1].status == "ran"
    assert any(e.message.startswith("step 150/150") for e in field_events)
    fitting = [e.message for e in job["events"] if e.stage == "appearance"]
    assert any(m.startswith("step 200/200") for m in fitting)
    assert any("faces" in e.message for e in job["events"] if e.stage == "mesh")


def test_second_run_skips_complete_stages(job):
    again = run_job(job["store"].url, JOB, job["config"])
    assert statuses(again) == {
        **dict.fromkeys(BUILT, "cached"),
        **dict.fromkeys(NOT_BUILT, "not built"),
    }
    first = {row["stage"]: row["wall_s"] for row in job["result"].timings["stages"]}
    assert {row["stage"]: row["wall_s"] for row in again.timings["stages"]} == first
    assert again.figures == job["result"].figures


def test_a_corrupted_output_reruns_its_stage_only(job):
    store = job["store"]
    image = job_file(store, "input/images/view_03.png")
    original = image.read_bytes()
    image.write_bytes(b"corrupt")
    again = run_job(store.url, JOB, job["config"])
    assert statuses(again)["ingest"] == "ran"
    assert statuses(again)["poses"] == statuses(again)["field"] == "cached"  # same outputs again
    assert image.read_bytes() == original
    log = job_file(store, "report/log.txt").read_text()
    assert "input/images/view_03.png does not match its checksum" in log


def write_photos(folder: Path, count: int) -> Path:
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        pixels = rng.integers(0, 255, size=(48, 64, 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"photo_{k}.jpg")
    return folder


def test_photos_go_through_ingest_and_colmap(tmp_path):
    from pipeline.sample_scene import write_sample

    write_sample(tmp_path / "sample", views=24, width=320, height=240, supersample=1)
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "photos", tmp_path / "sample" / "images")
    result = run_job(store.url, "photos", resolve("tiny"), stages=METHODS["bakedsdf"][:2])
    assert result.status == "succeeded", result.error
    poses = result.figures["poses"]
    assert poses["source"] == "colmap" and poses["num_images"] == 24
    assert poses["num_registered"] >= 12
    job = store.root / "jobs" / "photos"
    assert len(list((job / "input").glob("*.jpg"))) == 24
    assert (job / "poses" / "sparse" / "cameras.bin").is_file()
    assert (job / "poses" / "colmap.log").stat().st_size > 0
    assert result.figures["ingest"] == {"source": "photos", "photos": 24, "downscaled": 0}


def test_user_error_fails_its_stage_at_once(tmp_path):
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "two", write_photos(tmp_path / "two", 2))
    result = run_job(store.url, "two", resolve("tiny"))
    assert result.status == "failed" and result.failed_stage == "ingest"
    assert result.error_kind == "input" and "only 2 photo(s)" in result.error
    assert statuses(result) == {
        "ingest": "failed",
        **dict.fromkeys(BUILT[1:], "not run"),
    }
    log = (store.root / "jobs" / "two" / "report" / "log.txt").read_text()
    assert "attempt 2" not in log and "failed (input): only 2 photo(s)" in log


def fail_once(marker: Path, how: str, store, job_id, config, progress):
    """A stand-in stage: the first call fails (`transient`: TransientError; `crash`: the worker
    process dies), later calls succeed."""
    if not marker.exists():
        marker.touch()
        if how == "crash":
            os._exit(1)
        raise TransientError("simulated")
    store.put_bytes(stage_manifest.job_key(job_id, "flaky/out.txt"), b"ok")
    return {"attempted": how}


@pytest.mark.parametrize("how", ["transient", "crash"])
def test_transient_errors_and_lost_workers_cost_a_retry(tmp_path, how):
    store = DirectoryStore(tmp_path / "store")
    upload_source(store, "flaky", write_photos(tmp_path / "photos", 3))
    stage = Stage(
        "flaky", functools.partial(fail_once, tmp_path / "marker", how), needs=("upload",)
    )
    result = run_job(store.url, "flaky", resolve("tiny"), stages=[stage])
    assert result.status == "succeeded"
    row = result.timings["stages"][0]
    assert row["status"] == "ran" and row["retries"] == 1 and row["tasks"] == 1
    assert (store.root / "jobs" / "flaky" / "flaky" / "out.txt").read_bytes() == b"ok"

"""`kiln geometry` on job folders laid out as `kiln reconstruct` writes them: the mesh goes back
to the truth's frame through the field's scene transform, and through the camera alignment when
the job posed its photos with COLMAP."""

import json

import numpy as np
import pytest
import trimesh
from PIL import Image

from pipeline.cameras import Camera, look_at
from pipeline.colmap_model import write_text_model
from pipeline.config import ReconstructionConfig
from pipeline.nerf_transforms import write_transforms
from pipeline.pose_alignment import Similarity
from pipeline.scene_normalization import SceneTransform
from services.cli.main import main
from tests.pipeline.test_geometry_metrics import scene

TRANSFORM = SceneTransform(np.array([0.3, -0.2, 0.4]), np.eye(3)[[1, 2, 0]], 0.25)
NAMES = [f"view_{k:03d}" for k in range(6)]


def orbit() -> list[Camera]:
    return [
        Camera(
            40.0, 40.0, 32.0, 24.0, 64, 48, look_at([5 * np.cos(a), 5 * np.sin(a), 2.0], [0, 0, 0])
        )
        for a in np.linspace(0, 2 * np.pi, len(NAMES), endpoint=False)
    ]


@pytest.fixture()
def truth(tmp_path):
    vertices, faces, thin = scene()
    folder = tmp_path / "truth"
    folder.mkdir()
    trimesh.Trimesh(vertices, faces, process=False).export(folder / "mesh.ply")
    np.save(folder / "thin_faces.npy", thin)
    (folder / "images").mkdir()
    for name in NAMES:
        Image.new("RGB", (64, 48)).save(folder / "images" / f"{name}.jpg")
    write_transforms(folder / "transforms.json", orbit(), [f"images/{n}.jpg" for n in NAMES])
    return folder


def write_job(folder, world_vertices, faces, transform, source="transforms.json", method="bog"):
    """The files `kiln geometry` reads, as the stages write them."""
    config = ReconstructionConfig().model_copy(update={"method": method})
    files = {
        "field/field.json": {"transform": transform.to_dict()},
        "report/config.json": config.model_dump(mode="json"),
        "poses/poses.json": {"source": source},
    }
    for name, content in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(json.dumps(content))
    (folder / "mesh").mkdir()
    normalised = transform.to_normalized(world_vertices).astype(np.float32)
    np.savez(folder / "mesh" / "mesh.npz", vertices=normalised, faces=faces.astype(np.int32))
    return folder


def scores(capsys, *argv) -> dict:
    assert main(["geometry", *map(str, argv), "--json", "--points", "20000"]) == 0
    return json.loads(capsys.readouterr().out)


def test_a_job_on_the_given_cameras_scores_its_mesh_in_their_frame(tmp_path, truth, capsys):
    vertices, faces, _ = scene()
    job = write_job(tmp_path / "job", vertices, faces, TRANSFORM)
    figures = scores(capsys, job, "--truth", truth)
    assert figures["chamfer"] < 1e-6 and figures["thin_recall_2_voxels"] == 1.0
    assert not figures["aligned_by_cameras"]
    resolution = ReconstructionConfig().fusion.resolution  # BOG's own grid
    assert figures["voxel_resolution"] == resolution
    assert figures["voxel"] == pytest.approx(4.0 / resolution / TRANSFORM.scale)


def test_a_colmap_posed_job_is_aligned_by_its_cameras(tmp_path, truth, capsys):
    """COLMAP's frame is the truth's under some similarity; the job's cameras and mesh are in
    it. The alignment undoes it, and the voxel is measured in the truth's units."""
    to_colmap = Similarity(2.0, np.eye(3)[[2, 0, 1]], np.array([1.0, 2.0, -1.0]))
    colmap_cameras = [
        c.with_pose(
            np.concatenate([to_colmap.rotation @ c.rotation, to_colmap.apply(c.centre)[:, None]], 1)
        )
        for c in orbit()
    ]
    job = tmp_path / "job"
    write_text_model(job / "poses" / "sparse", colmap_cameras, [f"{n}.jpg" for n in NAMES])
    vertices, faces, _ = scene()
    write_job(job, to_colmap.apply(vertices), faces, TRANSFORM, source="colmap", method="bakedsdf")
    figures = scores(capsys, job, "--truth", truth, "--voxel-resolution", "512")
    assert figures["aligned_by_cameras"] and figures["chamfer"] < 1e-6
    assert figures["voxel"] == pytest.approx(4.0 / 512 / TRANSFORM.scale / 2.0)


def test_a_folder_that_is_not_a_job_is_refused(tmp_path, truth, capsys):
    assert main(["geometry", str(tmp_path), "--truth", str(truth)]) == 2
    assert "is not a finished job folder" in capsys.readouterr().err
    job = write_job(tmp_path / "job", *scene()[:2], TRANSFORM)
    assert main(["geometry", str(job), "--truth", str(tmp_path)]) == 2
    assert "`kiln sample`" in " ".join(capsys.readouterr().err.split())


def write_field(folder, method: str, transform, density_bias: float = 0.0):
    """A job folder with a trained field as the field stage writes it: BakedSDF's starting
    field (f < 0 inside the ball of radius `field.init_radius` = 0.5), or a BOG grid whose
    density's output is shifted by `density_bias` (everywhere opaque or clear)."""
    import jax

    from pipeline.checkpoints import to_bytes
    from pipeline.config import resolve
    from pipeline.density_training import build_density_specs, init_density_params
    from pipeline.opacity_field import init_opacity_field
    from pipeline.opacity_training import build_opacity_specs
    from pipeline.sdf_training import build_specs, init_params

    config = resolve("tiny", method=method)
    background = (1.0, 1.0, 1.0)  # a masked scene: the plain starting ball
    files = {
        "field/field.json": {"transform": transform.to_dict(), "background": list(background)},
        "report/config.json": config.model_dump(mode="json"),
        "poses/poses.json": {"source": "transforms.json"},
    }
    if method == "bakedsdf":
        params = init_params(jax.random.PRNGKey(0), build_specs(config.field, background))
    else:
        specs = build_opacity_specs(config.opacity_field, config.proposal, background)
        params = init_opacity_field(jax.random.PRNGKey(0), specs.field)
        params["density"][-1]["b"] = params["density"][-1]["b"].at[0].add(density_bias)
        proposal = init_density_params(
            jax.random.PRNGKey(1), build_density_specs(config.proposal, background)
        )
        files["proposal/field.json"] = files["field/field.json"]
        (folder / "proposal").mkdir(parents=True)
        (folder / "proposal" / "params.npz").write_bytes(to_bytes(proposal, 0))
    for name, content in files.items():
        (folder / name).parent.mkdir(parents=True, exist_ok=True)
        (folder / name).write_text(json.dumps(content))
    (folder / "field" / "params.npz").write_bytes(to_bytes(params, 0))
    return folder, config


def field_scores(capsys, job, truth, *extra) -> dict:
    assert (
        main(["geometry", str(job), "--truth", str(truth), "--stage", "field", "--json", *extra])
        == 0
    )
    return json.loads(capsys.readouterr().out)


def test_the_field_stage_scores_the_sdf_inside_its_zero_set(tmp_path, truth, capsys):
    """The rod (world (2, 2, 0.1 .. 1.6)) lies inside the starting ball when the scene is
    centred on it, and 0.4 outside it when centred on the box."""
    on_rod = SceneTransform(np.array([2.0, 2.0, 0.85]), np.eye(3), 0.25)
    job, config = write_field(tmp_path / "jobs" / "on", "bakedsdf", on_rod)
    figures = field_scores(capsys, job, truth)
    assert figures["stage"] == "field" and figures["surface"] == "f < 0 at the voxel centre"
    assert figures["voxel_resolution"] == config.mesh.resolution
    assert figures["voxel"] == pytest.approx(4.0 / config.mesh.resolution / 0.25)
    assert figures["thin_recall_2_voxels"] == 1.0
    off_rod = SceneTransform(np.array([-1.0, 0.0, 0.5]), np.eye(3), 0.25)
    job, _ = write_field(tmp_path / "jobs" / "off", "bakedsdf", off_rod)
    assert (
        field_scores(capsys, job, truth, "--voxel-resolution", "64")["thin_recall_2_voxels"] == 0.0
    )


@pytest.mark.parametrize("bias, recall", [(30.0, 1.0), (-30.0, 0.0)])
def test_the_field_stage_scores_a_bog_grid_on_its_own_resolution(
    tmp_path, truth, capsys, bias, recall
):
    job, config = write_field(tmp_path / "jobs" / "job", "bog", TRANSFORM, density_bias=bias)
    figures = field_scores(capsys, job, truth)
    assert figures["surface"] == "opacity > 1/2"
    assert figures["voxel_resolution"] == config.opacity_field.resolution
    assert figures["thin_recall_2_voxels"] == recall
    other = str(config.opacity_field.resolution * 2)
    assert (
        main(
            [
                "geometry",
                str(job),
                "--truth",
                str(truth),
                "--stage",
                "field",
                "--voxel-resolution",
                other,
            ]
        )
        == 2
    )
    assert "a BOG field is its grid" in capsys.readouterr().err


def test_the_field_stage_needs_a_trained_field(tmp_path, truth, capsys):
    job = write_job(tmp_path / "job", *scene()[:2], TRANSFORM)
    assert main(["geometry", str(job), "--truth", str(truth), "--stage", "field"]) == 2
    assert "has no trained field" in capsys.readouterr().err

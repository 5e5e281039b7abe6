"""`kiln geometry`: a finished job's mesh scored against the true mesh of a scene.

The truth is what `kiln sample` writes (`mesh.ply`, `thin_faces.npy`, `transforms.json`). The
job's mesh (`<stage>/mesh.npz`, normalised scene coordinates) goes back to the photos' world
frame with the field's scene transform; when the job posed its photos with COLMAP, that frame is
COLMAP's, and the mesh is then aligned to the truth by the similarity that takes the job's
camera centres onto the true ones (pipeline/pose_alignment.py). The figures are
pipeline/geometry_metrics.py's.

`--stage field` scores the trained field itself, before any meshing: the share of points on
the thin structures within 2 voxels of an occupied voxel of the R^3 grid (BOG: opacity above
1/2 on its own grid; BakedSDF: f < 0 at the centres of the mesh stage's grid), one definition
for both methods (pipeline/occupancy_recall.py).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pipeline.config import ReconstructionConfig
from pipeline.contraction import contract
from pipeline.errors import InputError
from pipeline.geometry_metrics import THIN_POINTS, read_sample_truth, score_geometry, thin_points
from pipeline.pose_alignment import matched_pose_errors, read_reference_cameras
from pipeline.scene_normalization import SceneTransform
from services.cli.console import key_value_table, out_console

STAGES = ("mesh", "simplify", "field")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "geometry",
        help="score a job's mesh against a scene's true mesh (Chamfer, thin recall, floaters)",
        description="Score the mesh of a finished job (JOB: the folder `kiln reconstruct` "
        "wrote, OUT/jobs/ID) against the true mesh in TRUTH (a folder `kiln sample` wrote): "
        "accuracy, completeness and Chamfer distance as fractions of the true box's diagonal, "
        "the share of thin-structure points within 2 voxels, and the share of faces farther "
        "than 5 % of the diagonal from any true surface (floaters). Faces outside the true "
        "box (an unbounded scene's background) are counted apart. `--stage field` scores the "
        "trained field before meshing: the share of thin-structure points within 2 voxels of "
        "an occupied voxel (BOG: opacity > 1/2; BakedSDF: f < 0 at the voxel centre).",
    )
    parser.add_argument("job", type=Path, metavar="JOB", help="a job folder, OUT/jobs/ID")
    parser.add_argument("--truth", type=Path, required=True, metavar="DIR", help="sample folder")
    parser.add_argument(
        "--stage",
        choices=STAGES,
        default="mesh",
        help="whose surface: a mesh stage's, or the field's occupied voxels (default: mesh)",
    )
    parser.add_argument(
        "--voxel-resolution",
        type=int,
        metavar="R",
        help="the grid whose voxel sets the thin-recall tolerance (default: the job's own, "
        "mesh.resolution or fusion.resolution; with --stage field, BakedSDF's grid, default "
        "mesh.resolution: a BOG field has its own, opacity_field.resolution)",
    )
    parser.add_argument("--points", type=int, default=200_000, help="samples each way")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    figures = score_field(args) if args.stage == "field" else score_mesh(args)
    if args.json:
        print(json.dumps(figures))
    else:
        out_console.print(key_value_table("geometry", figures))
    return 0


def score_mesh(args: argparse.Namespace) -> dict:
    vertices, faces, transform, config = read_job_mesh(args.job, args.stage)
    truth = read_sample_truth(args.truth)
    world = transform.to_world(vertices.astype(np.float64))
    aligned = align_to_truth(args.job, args.truth)
    if aligned is not None:
        world = aligned.apply(world)
    method = config["method"]
    resolution = args.voxel_resolution or (
        config["fusion"]["resolution"] if method == "bog" else config["mesh"]["resolution"]
    )
    # Both grids span contracted [-2, 2]^3, which is the normalised frame inside the unit ball.
    voxel = 4.0 / resolution / transform.scale * (aligned.scale if aligned is not None else 1.0)
    figures = {"job": str(args.job), "method": method, "stage": args.stage}
    figures |= {"voxel_resolution": resolution, "aligned_by_cameras": aligned is not None}
    return figures | score_geometry(world, faces, truth, voxel, points=args.points)


def score_field(args: argparse.Namespace) -> dict:
    """Thin recall of the job's trained field: its occupied voxels, before meshing."""
    from pipeline.occupancy_recall import occupancy_recall  # JAX (the grid's voxel size)

    transform, config = read_job_field(args.job)
    truth = read_sample_truth(args.truth)
    if not len(truth.thin_faces):
        raise InputError(f"{args.truth} has no thin faces to recall")
    on_thin = thin_points(truth)
    aligned = align_to_truth(args.job, args.truth)
    if aligned is not None:  # truth frame -> the job's COLMAP frame
        on_thin = (on_thin - aligned.translation) @ aligned.rotation / aligned.scale
    points = contract(transform.to_normalized(on_thin))
    resolution, occupied, surface = field_occupancy(args.job, config, args.voxel_resolution)
    voxel = 4.0 / resolution / transform.scale * (aligned.scale if aligned is not None else 1.0)
    return {
        "job": str(args.job),
        "method": config.method,
        "stage": "field",
        "surface": surface,
        "voxel_resolution": resolution,
        "voxel": voxel,
        "aligned_by_cameras": aligned is not None,
        "thin_points": THIN_POINTS,
        "thin_recall_2_voxels": occupancy_recall(points, occupied, resolution, radius=2.0),
    }


def field_occupancy(job: Path, config, resolution: int | None):
    """(R, occupied: voxels [n, 3] -> bool [n], what "occupied" means) of the job's field."""
    from pipeline.opacity_grid import GridOpacity  # JAX: only when a field is scored
    from pipeline.sdf_grid import FieldSdf
    from pipeline.voxel_traversal import voxel_centre
    from workers.artifact_store import open_store
    from workers.stages.grid import load_trained_field
    from workers.stages.opacity_field import load_opacity_field

    store, job_id = open_store(str(job.resolve().parent.parent)), job.resolve().name
    if config.method == "bog":
        own = config.opacity_field.resolution
        if resolution not in (None, own):
            raise InputError(
                f"a BOG field is its grid: it has R = {own} (opacity_field.resolution); "
                "leave --voxel-resolution out or give that"
            )
        params, _, specs, _ = load_opacity_field(store, job_id, config)
        alpha = GridOpacity(params, specs.field)
        return own, lambda voxels: alpha(voxels) > 0.5, "opacity > 1/2"
    resolution = resolution or config.mesh.resolution
    params, specs, _ = load_trained_field(store, job_id, config)
    sdf = FieldSdf(params["field"], specs.field)
    return (
        resolution,
        lambda voxels: sdf(np.asarray(voxel_centre(voxels, resolution))) < 0.0,
        "f < 0 at the voxel centre",
    )


def read_job_field(job: Path):
    """The field's scene transform and the job's config, from a job folder whose field stage
    has run."""
    files = {
        "field": job / "field" / "field.json",
        "params": job / "field" / "params.npz",
        "config": job / "report" / "config.json",
        "poses": job / "poses" / "poses.json",
    }
    missing = [str(path) for path in files.values() if not path.is_file()]
    if missing or job.resolve().parent.name != "jobs":
        raise InputError(
            f"{job} has no trained field (no {', '.join(missing) or 'jobs/ folder above it'}); "
            "give OUT/jobs/ID of a `kiln reconstruct` run whose field stage has run"
        )
    transform = SceneTransform.from_dict(json.loads(files["field"].read_text())["transform"])
    config = ReconstructionConfig.model_validate(json.loads(files["config"].read_text()))
    return transform, config


def read_job_mesh(job: Path, stage: str) -> tuple[np.ndarray, np.ndarray, SceneTransform, dict]:
    """The stage's mesh (normalised coordinates), the field's scene transform and the job's
    config, from a job folder."""
    files = {
        "mesh": job / stage / "mesh.npz",
        "field": job / "field" / "field.json",
        "config": job / "report" / "config.json",
        "poses": job / "poses" / "poses.json",
    }
    missing = [str(path) for path in files.values() if not path.is_file()]
    if missing:
        raise InputError(
            f"{job} is not a finished job folder (no {', '.join(missing)}); give OUT/jobs/ID "
            "of a `kiln reconstruct` run whose mesh stage has run"
        )
    with np.load(files["mesh"]) as mesh:
        vertices, faces = mesh["vertices"], mesh["faces"]
    transform = SceneTransform.from_dict(json.loads(files["field"].read_text())["transform"])
    return vertices, faces, transform, json.loads(files["config"].read_text())


def align_to_truth(job: Path, truth: Path):
    """The similarity from the job's COLMAP frame to the truth's, or None when the job used the
    given cameras (its world frame is the truth's)."""
    summary = json.loads((job / "poses" / "poses.json").read_text())
    if summary.get("source") == "transforms.json":
        return None
    estimated = read_reference_cameras(job / "poses" / "sparse")
    reference = read_reference_cameras(truth / "transforms.json")
    return matched_pose_errors(estimated, reference).alignment

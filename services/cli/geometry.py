"""`kiln geometry`: a finished job's mesh scored against the true mesh of a scene.

The truth is what `kiln sample` writes (`mesh.ply`, `thin_faces.npy`, `transforms.json`). The
job's mesh (`<stage>/mesh.npz`, normalised scene coordinates) goes back to the photos' world
frame with the field's scene transform; when the job posed its photos with COLMAP, that frame is
COLMAP's, and the mesh is then aligned to the truth by the similarity that takes the job's
camera centres onto the true ones (pipeline/pose_alignment.py). The figures are
pipeline/geometry_metrics.py's.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.geometry_metrics import read_sample_truth, score_geometry
from pipeline.pose_alignment import matched_pose_errors, read_reference_cameras
from pipeline.scene_normalization import SceneTransform
from services.cli.console import key_value_table, out_console

STAGES = ("mesh", "simplify")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "geometry",
        help="score a job's mesh against a scene's true mesh (Chamfer, thin recall, floaters)",
        description="Score the mesh of a finished job (JOB: the folder `kiln reconstruct` "
        "wrote, OUT/jobs/ID) against the true mesh in TRUTH (a folder `kiln sample` wrote): "
        "accuracy, completeness and Chamfer distance as fractions of the true box's diagonal, "
        "the share of thin-structure points within 2 voxels, and the share of faces farther "
        "than 5 % of the diagonal from any true surface (floaters). Faces outside the true "
        "box (an unbounded scene's background) are counted apart.",
    )
    parser.add_argument("job", type=Path, metavar="JOB", help="a job folder, OUT/jobs/ID")
    parser.add_argument("--truth", type=Path, required=True, metavar="DIR", help="sample folder")
    parser.add_argument(
        "--stage", choices=STAGES, default="mesh", help="whose mesh (default: mesh)"
    )
    parser.add_argument(
        "--voxel-resolution",
        type=int,
        metavar="R",
        help="the grid whose voxel sets the thin-recall tolerance (default: the job's own, "
        "mesh.resolution or fusion.resolution)",
    )
    parser.add_argument("--points", type=int, default=200_000, help="samples each way")
    parser.add_argument("--json", action="store_true", help="print the figures as JSON")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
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
    figures |= score_geometry(world, faces, truth, voxel, points=args.points)
    if args.json:
        print(json.dumps(figures))
    else:
        out_console.print(key_value_table("geometry", figures))
    return 0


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

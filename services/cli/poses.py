"""`kiln poses`: camera poses for a folder of photos (the ingest and poses stages)."""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from pipeline.config import ReconstructionConfig
from pipeline.ingest import ingest_photos
from pipeline.pose_alignment import compare_to_reference, read_reference_cameras
from pipeline.poses import estimate_poses
from services.cli.console import err_console, key_value_table, out_console, progress_bar
from services.cli.options import add_config_options, config_from_args


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "poses",
        help="recover camera poses from photos (COLMAP)",
        description="Validate the photos in PHOTOS, run structure from motion (SIFT, matching, "
        "incremental mapping, undistortion) and write under OUT: input/ (the validated photos), "
        "sparse/ (the undistorted COLMAP model), images/ (undistorted photos), poses.json (a "
        "summary: registered and unregistered photos, reprojection error, the normalising "
        "transform), config.json and colmap.log.",
    )
    parser.add_argument("photos", type=Path, metavar="PHOTOS", help="folder of photos")
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument(
        "--ground-truth",
        type=Path,
        metavar="PATH",
        help="transforms.json or COLMAP model of the true cameras: adds pose errors after a "
        "similarity alignment to the summary",
    )
    parser.add_argument(
        "--threads", type=int, default=os.cpu_count(), help="CPU threads for COLMAP (default: all)"
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_config_options(parser, default_preset="standard")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args)
    summary = run_poses(
        args.photos,
        args.out,
        config,
        threads=args.threads,
        ground_truth=args.ground_truth,
        show_progress=not args.json,
    )
    print_summary(summary, args.out, as_json=args.json)
    return 0


def run_poses(
    photos: Path,
    out: Path,
    config: ReconstructionConfig,
    *,
    threads: int | None,
    ground_truth: Path | None = None,
    show_progress: bool = True,
) -> dict:
    """Ingest and poses into `out`; the summary written to `out/poses.json`."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(config.model_dump_json(indent=2))
    with progress_bar("ingest", enabled=show_progress) as update:
        report = ingest_photos(
            photos, out / "input", config.ingest, lambda d, n: update(d / n, f"{d}/{n}")
        )
    with progress_bar("poses", enabled=show_progress) as update:
        result = estimate_poses(
            out / "input",
            out,
            config.poses,
            seed=config.seed,
            num_threads=threads,
            progress=update,
        )
    summary = result.to_dict()
    summary["downscaled_photos"] = report.resized
    if ground_truth:
        summary["ground_truth"] = compare_to_reference(
            read_reference_cameras(out / "sparse"), read_reference_cameras(ground_truth)
        )
    (out / "poses.json").write_text(json.dumps(summary, indent=2))
    return summary


def print_summary(summary: dict, out: Path, as_json: bool) -> None:
    if as_json:
        print(json.dumps(summary))
        return
    rows = {
        "registered": f"{summary['num_registered']} of {summary['num_images']}",
        "unregistered": summary["unregistered"],
        "3D points": summary["num_points"],
        "mean reprojection error (px)": summary["mean_reprojection_error"],
        "matcher": summary["matcher"],
        **{f"{step} (s)": seconds for step, seconds in summary["seconds"].items()},
    }
    for key, value in summary.get("ground_truth", {}).items():
        rows[f"ground truth: {key.replace('_', ' ')}"] = value
    out_console.print(key_value_table("camera poses", rows))
    err_console.print(
        f"model in {out / 'sparse'}, undistorted photos in {out / 'images'}, "
        f"summary in {out / 'poses.json'}"
    )

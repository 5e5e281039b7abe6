"""`kiln demo`: the bundled sample through every stage Kiln has so far."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from pipeline.pose_alignment import compare_to_reference, read_reference_cameras
from services.cli.console import err_console, key_value_table, out_console, progress_bar
from services.cli.options import add_config_options, config_from_args
from services.cli.reconstruct import StageBars, print_result

JOB = "sample"


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run what Kiln has on the bundled sample scene",
        description="Render the bundled sample scene (photos plus their true cameras and "
        "mesh) and run a reconstruction job on the photos with every stage built so far "
        "(ingest, poses with COLMAP, field, grid, mesh) as Ray tasks on a local Ray. Prints "
        "the per-stage time table and checks the recovered cameras against the true ones. "
        "At the default `preview` preset the field alone takes 10-17 minutes on 2 CPU "
        "cores; `--preset tiny` takes about 4 minutes in all.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("kiln-data/demo"),
        metavar="DIR",
        help="working folder (default kiln-data/demo); a second run resumes",
    )
    parser.add_argument("--views", type=int, default=48, help="sample photos (default 48)")
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    # JAX- and Ray-backed: loaded only when run.
    from pipeline.sample_scene import write_sample
    from workers.artifact_store import open_store
    from workers.job_driver import run_job, upload_source

    config = config_from_args(args)
    start = time.perf_counter()
    sample_dir = args.out / "sample"
    with progress_bar("sample") as update:
        write_sample(
            sample_dir,
            seed=config.seed,
            views=args.views,
            progress=lambda done, total: update(done / total, f"{done}/{total} views"),
        )
    store = open_store(str(args.out))
    upload_source(store, JOB, sample_dir / "images")
    with StageBars(enabled=True) as bars:
        result = run_job(store.url, JOB, config, on_progress=bars.update)
    job_dir = args.out.resolve() / "jobs" / JOB
    print_result(result, job_dir)
    if (job_dir / "poses" / "sparse").is_dir():
        errors = compare_to_reference(
            read_reference_cameras(job_dir / "poses" / "sparse"),
            read_reference_cameras(sample_dir / "transforms.json"),
        )
        out_console.print(key_value_table("recovered cameras vs the true ones", errors))
    out_console.print(f"demo finished in {time.perf_counter() - start:.1f} s")
    if (job_dir / "mesh" / "mesh.ply").is_file():
        err_console.print(
            f"mesh: {job_dir / 'mesh' / 'mesh.ply'} (true mesh: {sample_dir / 'mesh.ply'})"
        )
    return 0 if result.status != "failed" else 1

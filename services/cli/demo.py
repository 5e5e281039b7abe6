"""`kiln demo`: the bundled sample through every stage Kiln has so far."""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from services.cli.console import err_console, out_console, progress_bar
from services.cli.options import add_config_options, config_from_args
from services.cli.poses import print_summary, run_poses

# Stages of design.md that are not built yet, in pipeline order.
NOT_BUILT = ("field", "grid", "mesh", "simplify", "appearance", "export", "evaluate")


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="run what Kiln has on the bundled sample scene",
        description="Render the bundled sample scene and run the stages built so far on it "
        "(ingest, poses), checking the recovered cameras against the true ones. The stages "
        f"not built yet ({', '.join(NOT_BUILT)}) are listed, not run.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("kiln-data/demo"),
        metavar="DIR",
        help="working folder (default kiln-data/demo)",
    )
    parser.add_argument("--views", type=int, default=48, help="sample photos (default 48)")
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.sample_scene import write_sample  # JAX-backed: loaded only when run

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
    poses_dir = args.out / "poses"
    summary = run_poses(
        sample_dir / "images",
        poses_dir,
        config,
        threads=os.cpu_count(),
        ground_truth=sample_dir / "transforms.json",
    )
    print_summary(summary, poses_dir, as_json=False)
    out_console.print(
        f"demo finished in {time.perf_counter() - start:.1f} s. Not built yet, so not run: "
        f"{', '.join(NOT_BUILT)}; no mesh or viewer link yet."
    )
    err_console.print(f"outputs in {args.out}")
    return 0

"""`kiln sample`: render the bundled procedural sample scene."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.errors import InputError
from services.cli.console import err_console, key_value_table, out_console, progress_bar


def parse_size(text: str) -> tuple[int, int]:
    width, sep, height = text.lower().partition("x")
    try:
        size = int(width), int(height)
    except ValueError:
        size = None
    if not sep or size is None or min(size) < 16:
        raise argparse.ArgumentTypeError(f"size must look like 480x360 (each >= 16), got {text!r}")
    return size


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "sample",
        help="render the bundled sample scene (photos + ground truth)",
        description="Render Kiln's procedural sample scene deterministically: textured solids "
        "on a textured ground plus thin rods and a wire fence, seen from an orbit. Writes "
        "images/ (JPEG photos), transforms.json and sparse/0/ (the true cameras, as NeRF and "
        "COLMAP text), mesh.ply (the true mesh), thin_faces.npy (faces of thin structures) and "
        "scene.json. The same seed gives the same bytes.",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR", help="output folder")
    parser.add_argument("--seed", type=int, default=0, help="scene and orbit seed (default 0)")
    parser.add_argument("--views", type=int, default=48, help="number of photos (default 48)")
    parser.add_argument(
        "--size", type=parse_size, default=(480, 360), metavar="WxH", help="default 480x360"
    )
    parser.add_argument("--json", action="store_true", help="print the summary as JSON")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from pipeline.sample_scene import write_sample  # JAX-backed: loaded only when run

    if args.views < 3:
        raise InputError(f"--views must be at least 3, got {args.views}")
    width, height = args.size
    with progress_bar("render", enabled=not args.json) as update:
        summary = write_sample(
            args.out,
            seed=args.seed,
            views=args.views,
            width=width,
            height=height,
            progress=lambda done, total: update(done / total, f"{done}/{total} views"),
        )
    rows = {
        "photos": len(summary.image_paths),
        "size": f"{width}x{height}",
        "faces": summary.faces,
        "thin-structure faces": summary.thin_faces,
        "seconds": round(summary.seconds, 2),
        "folder": str(summary.out_dir),
    }
    if args.json:
        print(json.dumps(rows))
    else:
        out_console.print(key_value_table("sample scene", rows))
        err_console.print(f"next: kiln poses {summary.out_dir / 'images'} --out POSES_DIR")
    return 0

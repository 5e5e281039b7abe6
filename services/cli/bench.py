"""`kiln bench NAME`: benchmarks, each figure a ratio against a peer measured in the same run."""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

from rich.table import Table

from pipeline.errors import InputError
from services.cli.console import out_console
from services.cli.options import add_config_options, config_from_args


def _field(args: argparse.Namespace) -> dict:
    from workers.field_benchmark import benchmark_field

    return benchmark_field(config_from_args(args).field, steps=args.steps)


def _mesh(args: argparse.Namespace) -> dict:
    from workers.mesh_benchmark import benchmark_mesh

    return benchmark_mesh(resolutions=args.resolutions)


def _fusion(args: argparse.Namespace) -> dict:
    from workers.fusion_benchmark import benchmark_fusion

    return benchmark_fusion()


def _simplify(args: argparse.Namespace) -> dict:
    from workers.simplify_benchmark import benchmark_simplify

    return benchmark_simplify(resolution=args.simplify_resolution, ratio=args.ratio)


def _raster(args: argparse.Namespace) -> dict:
    from workers.raster_benchmark import benchmark_raster

    return benchmark_raster(views=args.views)


def _viewer(args: argparse.Namespace) -> dict:
    from workers.viewer_benchmark import benchmark_viewer

    width, _, height = args.size.partition("x")
    if not (width.isdigit() and height.isdigit()):
        raise InputError(f"--size must be WIDTHxHEIGHT, e.g. 1280x720, not {args.size!r}")
    return benchmark_viewer(scenes=args.scene, size=(int(width), int(height)), frames=args.frames)


def _api(args: argparse.Namespace) -> dict:
    from services.api_benchmark import benchmark_api

    return benchmark_api(total_mb=args.upload_mb, clients=args.clients, seconds=args.seconds)


# The workers/ modules load only when their benchmark runs: some import JAX.
BENCHES: dict[str, Callable[[argparse.Namespace], dict]] = {
    "field": _field,
    "mesh": _mesh,
    "fusion": _fusion,
    "simplify": _simplify,
    "raster": _raster,
    "viewer": _viewer,
    "api": _api,
}

DESCRIPTION = """\
Run a benchmark and print its rows and ratios (one JSON object with --json).
  field   training throughput (rays/s, samples/s) of the field's jitted step on one process,
          two processes joined over gloo and two local devices, with the scaling efficiency of
          each; the preset's field configuration sets the model and batch size.
  mesh    block marching cubes of an analytic SDF on 2 Ray workers against skimage's marching
          cubes of the dense grid: seconds and peak RSS per resolution (--resolutions).
  fusion  50 depth maps (640x480) fused into one 512^3 truncated signed-distance grid by Kiln
          and by Open3D 0.19 (pip install -e '.[bench]'): seconds, peak RSS, and the Chamfer
          distance between the meshes in voxels; a missing Open3D is reported, not faked.
  simplify  quadric decimation of a 3.6M-face closed mesh to 10 %: Kiln's chunks on 2 Ray
          workers against one fast-simplification call and pymeshlab (the bench extra):
          seconds, peak RSS, mean and Hausdorff distance to the input, watertightness.
  raster  rays/s of the rasteriser (Embree, one ray per pixel centre) on a 1M-face mesh at
          640x480 on 1 and 2 Ray workers, against bare embreex calls on one thread.
  viewer  milliseconds per frame of the web viewer in headless Chromium (SwiftShader without
          a GPU) at --size: SG shader without and with TAA against the same mesh drawn with
          its vertex colour only; the sample as a 530k-face BakedSDF asset and any --scene.
  api     the REST API (`kiln serve` in its own process) over loopback: a --upload-mb photo
          set uploaded in chunks against a plain file copy of the same bytes, the API's peak
          RSS meanwhile, and p50 / p99 latency of job status at --clients concurrent clients
          for --seconds against /healthz under the same load.
"""


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="run a benchmark (JSON with --json)",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("name", choices=tuple(BENCHES), help="which benchmark")
    parser.add_argument(
        "--steps", type=int, default=6, help="field: steps per case (first compiles)"
    )
    parser.add_argument(
        "--resolutions",
        type=int,
        nargs="+",
        default=[256, 512, 1024, 2048],
        metavar="R",
        help="mesh: grid resolutions (default 256 512 1024 2048; the dense peer runs up to 512)",
    )
    parser.add_argument(
        "--simplify-resolution",
        type=int,
        default=800,
        metavar="R",
        help="simplify: marching-cubes grid points per axis of the input (800: about 3.6M faces)",
    )
    parser.add_argument(
        "--ratio", type=float, default=0.1, help="simplify: fraction of faces to keep"
    )
    parser.add_argument("--views", type=int, default=48, help="raster: 640x480 views")
    parser.add_argument(
        "--scene",
        type=Path,
        action="append",
        metavar="GLB",
        help="viewer: also an exported scene.glb or scene.glb.gz (repeatable)",
    )
    parser.add_argument("--size", default="1280x720", help="viewer: canvas size (1280x720)")
    parser.add_argument("--frames", type=int, default=60, help="viewer: frames per case (60)")
    parser.add_argument("--upload-mb", type=int, default=500, help="api: photo set size (500)")
    parser.add_argument("--clients", type=int, default=200, help="api: concurrent clients (200)")
    parser.add_argument("--seconds", type=float, default=20.0, help="api: load duration (20 s)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    result = BENCHES[args.name](args)
    if args.json:
        print(json.dumps(result))
        return 0
    print_result(result)
    return 0


def print_result(result: dict) -> None:
    table = Table(title=f"kiln bench {result['bench']}", title_justify="left")
    columns = list(dict.fromkeys(k for row in result["rows"] for k in row))
    for column in columns:
        table.add_column(column)
    for row in result["rows"]:
        table.add_row(*(_cell(row.get(c, "")) for c in columns))
    out_console.print(table)
    for name, value in result["ratios"].items():
        out_console.print(f"{name}: {value:.3f}")


def _cell(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)

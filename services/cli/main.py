"""`kiln`: the command line.

Each subcommand lives in its own module with `add_parser(subparsers)` and `run(args) -> int`.
A `KilnError` (bad input, bad config) prints its message and exits with status 2; anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.errors import KilnError
from services.cli import (
    bench,
    client,
    config_cmd,
    demo,
    geometry,
    keys,
    poses,
    reconstruct,
    sample,
    serve,
    view,
)
from services.cli.console import error
from workers import compile_cache, huge_pages

COMMANDS = (
    sample,
    poses,
    reconstruct,
    demo,
    view,
    geometry,
    config_cmd,
    bench,
    serve,
    keys,
    client,
)

DESCRIPTION = """\
Kiln turns a set of photos into a real-time renderable 3D scene (BakedSDF or Binary Opacity
Grids): camera poses with COLMAP, a neural field in JAX, a baked mesh with a spherical-Gaussian
appearance model, exported as glTF with a web viewer.

`kiln reconstruct` runs a whole BakedSDF job on this machine (every stage as Ray tasks, a
per-stage time table, held-out quality, scene.glb.gz); `kiln demo` does it on the bundled
sample; `kiln view` opens a scene in the web viewer. `kiln serve` runs the REST API (jobs under
/v1, OpenAPI at /docs) with `kiln keys create` for its API keys. `kiln bench` measures each
stage against a named peer.
"""


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="kiln",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for command in COMMANDS:
        command.add_parser(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 0
    if args.command != "bench":  # benchmarks count compiling as part of what they measure
        compile_cache.enable()  # before any command loads JAX; inherited by its processes
    huge_pages.enable()  # for the processes it starts outside a job (the benchmarks' own Ray)
    try:
        return args.run(args)
    except KilnError as err:
        error(str(err))
        return 2
    except KeyboardInterrupt:
        error("interrupted")
        return 130


if __name__ == "__main__":
    sys.exit(main())

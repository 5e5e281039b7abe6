"""`kiln`: the command line.

Each subcommand lives in its own module with `add_parser(subparsers)` and `run(args) -> int`.
A `KilnError` (bad input, bad config) prints its message and exits with status 2; anything else
is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import sys

from pipeline.errors import KilnError
from services.cli import bench, config_cmd, demo, poses, reconstruct, sample
from services.cli.console import error

COMMANDS = (sample, poses, reconstruct, demo, config_cmd, bench)

DESCRIPTION = """\
Kiln turns a set of photos into a real-time renderable 3D scene (BakedSDF or Binary Opacity
Grids): camera poses with COLMAP, a neural field in JAX, a baked mesh with a spherical-Gaussian
appearance model, exported as glTF.

Built so far: the bundled sample scene (`kiln sample`), the poses stage (`kiln poses`), the
BakedSDF field's training code with its benchmark (`kiln bench field`), and `kiln reconstruct`,
which runs the built stages (ingest, poses, field) as Ray tasks with a per-stage time table and
lists the stages still to come. `kiln demo` runs ingest and poses on the sample.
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

"""`kiln config`: print the resolved configuration of a preset with overrides."""

from __future__ import annotations

import argparse
import json

from services.cli.console import out_console
from services.cli.options import add_config_options, config_from_args


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "config",
        help="show the configuration a preset and overrides resolve to",
        description="Print the full configuration (JSON) that a preset plus a config file plus "
        "--set overrides resolve to, with every key a job would use.",
    )
    add_config_options(parser, default_preset="standard")
    parser.add_argument("--method", choices=["bakedsdf", "bog"], help="reconstruction method")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    config = config_from_args(args, method=args.method)
    out_console.print_json(json.dumps(config.model_dump()))
    return 0

"""Command-line options shared by the subcommands that take a reconstruction config."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipeline.config import PRESETS, ReconstructionConfig, resolve


def add_config_options(parser: argparse.ArgumentParser, default_preset: str) -> None:
    group = parser.add_argument_group("configuration")
    group.add_argument(
        "--preset",
        default=default_preset,
        choices=list(PRESETS),
        help=f"a named set of parameters (default: {default_preset}); see `kiln config`",
    )
    group.add_argument("--config", type=Path, metavar="FILE", help="YAML or JSON file of overrides")
    group.add_argument(
        "--set",
        dest="assignments",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one value, e.g. --set poses.max_num_features=4096 (repeatable)",
    )


def config_from_args(args: argparse.Namespace, method: str | None = None) -> ReconstructionConfig:
    return resolve(args.preset, method=method, file=args.config, assignments=args.assignments)

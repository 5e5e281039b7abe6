"""`kiln bench NAME`: benchmarks, each figure a ratio against a peer measured in the same run."""

from __future__ import annotations

import argparse
import json

from rich.table import Table

from services.cli.console import out_console
from services.cli.options import add_config_options, config_from_args

BENCHES = ("field",)


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "bench",
        help="run a benchmark (JSON with --json)",
        description="Run a benchmark and print its rows and ratios. `field`: training "
        "throughput (rays/s, samples/s) of the field's jitted step on one process, on two "
        "processes joined over gloo, and on two local devices, with the scaling efficiency of "
        "each; the preset's field configuration sets the model and batch size.",
    )
    parser.add_argument("name", choices=BENCHES, help="which benchmark")
    parser.add_argument("--steps", type=int, default=6, help="steps per case (first compiles)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from workers.field_benchmark import benchmark_field

    result = benchmark_field(config_from_args(args).field, steps=args.steps)
    if args.json:
        print(json.dumps(result))
        return 0
    table = Table(title=f"kiln bench {result['bench']}", title_justify="left")
    columns = [k for k in result["rows"][0] if k not in ("impl",)]
    for column in columns:
        table.add_column(column)
    for row in result["rows"]:
        table.add_row(*(_cell(row[c]) for c in columns))
    out_console.print(table)
    for name, value in result["ratios"].items():
        out_console.print(f"{name}: {value:.3f}")
    return 0


def _cell(value) -> str:
    return f"{value:.4g}" if isinstance(value, float) else str(value)

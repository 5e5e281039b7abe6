"""`kiln serve`: the REST API (and its dispatcher) with the settings from `KILN_*`."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "serve",
        help="run the REST API (OpenAPI at /docs) and the job dispatcher",
        description="Serve the jobs API under /v1 with the settings from KILN_* variables "
        "(embedded defaults: SQLite and a directory store under KILN_DATA_DIR, ./kiln-data, "
        "and a local Ray per job). Create an API key first with `kiln keys create`.",
    )
    parser.add_argument("--host", default="127.0.0.1", help="address to listen on")
    parser.add_argument("--port", type=int, default=8000, help="port (default 8000)")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    import uvicorn

    from services.api.app import create_app

    uvicorn.run(create_app(), host=args.host, port=args.port, log_level="info")
    return 0

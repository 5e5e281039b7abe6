"""`kiln keys`: API keys in the job database (`KILN_DATABASE_URL`, else KILN_DATA_DIR's)."""

from __future__ import annotations

import argparse

from services.cli.console import out_console


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser("keys", help="create API keys for the REST API")
    actions = parser.add_subparsers(dest="action", metavar="ACTION", required=True)
    create = actions.add_parser(
        "create", help="print a new API key (shown once; only its hash is stored)"
    )
    create.add_argument("--name", required=True, help="who or what the key is for")
    create.add_argument("--admin", action="store_true", help="the key sees every job")
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from services.job_database import JobRepository, create_schema, make_engine
    from services.settings import Settings

    settings = Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.database)
    create_schema(engine)
    _, token = JobRepository(engine).create_key(args.name, admin=args.admin)
    out_console.print(token)
    return 0

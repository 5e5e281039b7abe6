"""`kiln demo`: the bundled sample through the embedded service, end to end.

Renders the sample scene, starts the REST API on 127.0.0.1 (the embedded defaults: SQLite and
a directory store under `--out`, a local Ray for the job's driver process), and is its own
client: it creates an API key and a job, uploads the photos, commits, follows the job stage by
stage, then prints the time table, the held-out quality table, where the scene is, a signed
web-viewer link and how the recovered cameras compare with the true ones; then it keeps
serving the API and the viewer until Ctrl-C (`--exit` stops after printing). A second run with
the same preset and settings finds its job (by idempotency key) and prints it again without
re-running.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import socket
import threading
import time
from pathlib import Path

from pipeline.config import load_file
from pipeline.pose_alignment import compare_to_reference, read_reference_cameras
from services.cli.client import FINISHED, Client
from services.cli.console import err_console, key_value_table, out_console, progress_bar
from services.cli.options import add_config_options
from services.cli.reconstruct import StageBars, quality_table, time_table


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "demo",
        help="the bundled sample scene through the embedded service",
        description="Render the bundled sample scene (photos plus their true cameras and "
        "mesh), start the REST API on 127.0.0.1 with the embedded defaults, and submit the "
        "photos to it as a job that runs every stage (ingest, poses with COLMAP, field, grid, "
        "mesh, simplify, appearance, export, evaluate). Prints the per-stage time table, the "
        "held-out quality table, where scene.glb.gz is and a web-viewer link, and keeps "
        "serving until Ctrl-C (--exit stops after printing); it also checks the recovered "
        "cameras against the true ones. At the default `preview` preset it takes about 13 "
        "minutes on 2 CPU cores, 8 of them the field; `--preset tiny --views 24` about 3.",
    )
    parser.add_argument(
        "--out",
        type=Path,
        default=Path("kiln-data/demo"),
        metavar="DIR",
        help="working folder (default kiln-data/demo); a second run finds its finished job",
    )
    parser.add_argument("--views", type=int, default=48, help="sample photos (default 48)")
    parser.add_argument(
        "--port",
        type=int,
        default=8000,
        help="the embedded API's port (default 8000; if taken, any)",
    )
    parser.add_argument(
        "--exit", action="store_true", help="stop after printing (default: serve until Ctrl-C)"
    )
    add_config_options(parser, default_preset="preview")
    parser.set_defaults(run=run)


def assignments(args: argparse.Namespace) -> list[str]:
    """The job's overrides: a `--config` file flattened to key.path=value, then `--set`s."""
    flat: list[str] = []

    def walk(prefix: str, node) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(f"{prefix}{key}.", value)
        else:
            flat.append(f"{prefix[:-1]}={json.dumps(node)}")

    if args.config:
        overrides = load_file(args.config)
        overrides.pop("preset", None)
        walk("", overrides)
    return flat + list(args.assignments)


def run(args: argparse.Namespace) -> int:
    from pipeline.sample_scene import write_sample  # JAX-backed: loaded only when run
    from services.settings import Settings

    start = time.perf_counter()
    sample_dir = args.out / "sample"
    with progress_bar("sample") as update:
        write_sample(
            sample_dir,
            views=args.views,
            progress=lambda done, total: update(done / total, f"{done}/{total} views"),
        )
    settings = Settings(data_dir=args.out / "service")
    with _EmbeddedServer(settings, args.port) as server:
        client = Client(server.url, server.token)
        overrides = assignments(args)
        job = _find_or_submit(client, args, sample_dir / "images", overrides)
        if job["state"] not in FINISHED:
            job = _follow(client, job)
        _report(client, job, settings, sample_dir)
        viewer = None
        if job["state"] == "succeeded":
            viewer = server.url + client.call("GET", f"/v1/jobs/{job['id']}/viewer").json()["url"]
            out_console.print(f"viewer: {viewer}", soft_wrap=True)  # one line, to copy
        out_console.print(f"demo finished in {time.perf_counter() - start:.1f} s")
        if viewer and not args.exit:
            err_console.print(
                f"serving the API and the viewer at {server.url} until Ctrl-C (--exit: stop "
                f"here; later: KILN_DATA_DIR={settings.data_dir} kiln serve, then the link)"
            )
            try:
                while server.thread.is_alive():
                    time.sleep(1.0)
            except KeyboardInterrupt:
                pass
    return 0 if job["state"] == "succeeded" else 1


def _report(client: Client, job: dict, settings, sample_dir: Path) -> None:
    """The time table, the quality table, where the files are, the cameras' errors."""
    timings = _get_json(client, job, "report/timings.json")
    metrics = _get_json(client, job, "report/metrics.json")
    job_dir = settings.data_dir.resolve() / "store" / "jobs" / job["id"]
    if timings:
        out_console.print(time_table(timings))
    if metrics and metrics.get("heldout_views"):
        out_console.print(quality_table(metrics))
    line = f"job {job['id']}: {job['state']}"
    if job["error"]:
        line += f"; stage {job['error_stage']} failed: {job['error']}"
    out_console.print(f"{line}; artifacts in {job_dir}", soft_wrap=True)
    scene = job_dir / "export" / "scene.glb.gz"
    if scene.is_file():
        out_console.print(f"scene: {scene}", soft_wrap=True)
    if (job_dir / "poses" / "sparse").is_dir():
        errors = compare_to_reference(
            read_reference_cameras(job_dir / "poses" / "sparse"),
            read_reference_cameras(sample_dir / "transforms.json"),
        )
        out_console.print(key_value_table("recovered cameras vs the true ones", errors))


def _find_or_submit(client: Client, args, photos: Path, overrides: list[str]) -> dict:
    """The demo's job for these settings: found again by its idempotency key, or created,
    uploaded and committed now. A failed or cancelled one is restarted (it resumes)."""
    identity = json.dumps([args.preset, args.views, overrides])
    body = {
        "preset": args.preset,
        "overrides": overrides,
        "idempotency_key": "demo-" + hashlib.sha256(identity.encode()).hexdigest()[:16],
    }
    job = client.call("POST", "/v1/jobs", json=body).json()
    if job["state"] == "uploading":
        files = sorted(photos.iterdir())
        with progress_bar("upload") as update:
            for done, path in enumerate(files, start=1):
                with path.open("rb") as handle:
                    parts = [("files", (path.name, handle))]
                    client.call("PUT", f"/v1/jobs/{job['id']}/files", files=parts)
                update(done / len(files), f"{done}/{len(files)} photos")
        job = client.call("POST", f"/v1/jobs/{job['id']}/commit").json()
    elif job["state"] in ("failed", "cancelled"):
        job = client.call("POST", f"/v1/jobs/{job['id']}/restart").json()
    return job


class _Event:
    """What StageBars reads, made from the job's status."""

    def __init__(self, stage: str, status: str, fraction: float, message: str = ""):
        self.stage, self.status, self.fraction, self.message = stage, status, fraction, message


def _follow(client: Client, job: dict) -> dict:
    """Poll the job, one progress bar per stage, until it ends."""
    current, began = None, time.perf_counter()
    with StageBars() as bars:
        while job["state"] not in FINISHED:
            time.sleep(1.0)
            job = client.call("GET", f"/v1/jobs/{job['id']}").json()
            stage = job["stage"]
            if stage and stage != current:
                if current:
                    bars.update(_Event(current, "ran", 1.0, f"{time.perf_counter() - began:.1f} s"))
                current, began = stage, time.perf_counter()
            if stage:
                bars.update(_Event(stage, "running", job["percent"] / 100, job["state"]))
        if current:
            status = "ran" if job["state"] == "succeeded" else job["state"]
            bars.update(_Event(current, status, 1.0, f"{time.perf_counter() - began:.1f} s"))
    return job


def _get_json(client: Client, job: dict, key: str) -> dict | None:
    artifacts = {a["key"] for a in client.call("GET", f"/v1/jobs/{job['id']}/artifacts").json()}
    if key not in artifacts:
        return None
    return client.call("GET", f"/v1/jobs/{job['id']}/artifacts/{key}").json()


def _free_port(wanted: int) -> int:
    """`wanted` if it can be bound on 127.0.0.1, else a port the system picks."""
    for port in (wanted, 0) if wanted else (0,):
        with socket.socket() as probe:
            try:
                probe.bind(("127.0.0.1", port))
            except OSError:
                continue
            return probe.getsockname()[1]
    raise RuntimeError("no free port on 127.0.0.1")


def _demo_key(repository, path: Path) -> str:
    """The demo's API key, kept in `path` (mode 600) so that a later run finds its jobs."""
    if path.is_file() and repository.authenticate(token := path.read_text().strip()):
        return token
    _, token = repository.create_key("kiln demo")
    path.touch(mode=0o600)
    path.write_text(token + "\n")
    return token


class _EmbeddedServer:
    """The API with its dispatcher on 127.0.0.1 in this process (at `port`, or a free port when
    that one is taken or 0); an API key."""

    def __init__(self, settings, port: int):
        self.settings = settings
        self.port = port

    def __enter__(self) -> _EmbeddedServer:
        import uvicorn

        from services.api.app import create_app
        from services.job_database import JobRepository, create_schema, make_engine

        engine = make_engine(self.settings.database)
        create_schema(engine)
        self.token = _demo_key(JobRepository(engine), self.settings.data_dir / "demo-api-key")
        engine.dispose()
        port = _free_port(self.port)
        self.url = f"http://127.0.0.1:{port}"
        config = uvicorn.Config(
            create_app(self.settings), host="127.0.0.1", port=port, log_level="warning"
        )
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if time.monotonic() > deadline or not self.thread.is_alive():
                raise RuntimeError(f"the embedded API did not start on {self.url}")
            time.sleep(0.05)
        err_console.print(f"embedded Kiln API at {self.url} (OpenAPI at {self.url}/docs)")
        return self

    def __exit__(self, *exc) -> None:
        self.server.should_exit = True
        self.thread.join(timeout=30)

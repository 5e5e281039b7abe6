"""`kiln submit`, `kiln status`, `kiln fetch`: the REST API from the command line.

The server is `--server` or `KILN_SERVER` (default http://127.0.0.1:8000), the key `--key` or
`KILN_API_KEY`. `submit` creates a job, uploads the photos (a folder, files or a zip) with a
progress bar, commits it and, with `--wait`, follows it to the end; `--json` prints the job's
final status object as the last line. A refusal by the server prints its message and exits
with status 2.

Every file goes up as a chunked upload (`services.chunked_uploads`), small ones too: one code
path, each file's sha256 checked by the server, a chunk lost to the network sent again
(`CHUNK_RETRIES` times, then the upload's status says which are still missing), and the
server never holds more than one chunk of a request. A small photo costs three requests
instead of a share of one multipart request, which over any link is little beside the bytes.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from collections.abc import Callable
from pathlib import Path

from pipeline.errors import InputError
from services.cli.console import err_console, out_console, progress_bar

CHUNK_RETRIES = 5
FINISHED = ("succeeded", "failed", "cancelled")


def add_parser(subparsers) -> None:
    """Adds three commands: submit, status, fetch."""
    submit = subparsers.add_parser("submit", help="upload photos to a Kiln server and queue a job")
    submit.add_argument("photos", type=Path, nargs="+", help="a folder, photo files or a .zip")
    submit.add_argument("--method", default="bakedsdf", choices=("bakedsdf", "bog"))
    submit.add_argument("--preset", default="preview", help="tiny, preview, standard, paper")
    submit.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE")
    submit.add_argument("--wait", action="store_true", help="follow the job until it ends")
    submit.add_argument(
        "--job",
        metavar="ID",
        help="continue the upload of this job (one that stopped before its commit): photos "
        "it holds are skipped, chunked uploads in progress resume",
    )
    _common(submit)
    submit.set_defaults(run=run_submit)

    status = subparsers.add_parser("status", help="a job's state, stage and progress")
    status.add_argument("job", help="job id")
    _common(status)
    status.set_defaults(run=run_status)

    fetch = subparsers.add_parser("fetch", help="download a job's artifacts")
    fetch.add_argument("job", help="job id")
    fetch.add_argument("-o", "--out", type=Path, default=Path("."), help="folder to write to")
    fetch.add_argument(
        "--all", action="store_true", help="every artifact, not just export/ and report/"
    )
    _common(fetch)
    fetch.set_defaults(run=run_fetch)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", default=os.environ.get("KILN_SERVER", "http://127.0.0.1:8000"))
    parser.add_argument("--key", default=os.environ.get("KILN_API_KEY"), help="API key")
    parser.add_argument("--json", action="store_true", help="print JSON")


class Client:
    def __init__(self, server: str, key: str | None):
        import httpx

        if not key:
            raise InputError("no API key: pass --key or set KILN_API_KEY (`kiln keys create`)")
        self.http = httpx.Client(
            base_url=server.rstrip("/"),
            headers={"Authorization": f"Bearer {key}"},
            timeout=httpx.Timeout(30.0, read=600.0),
        )

    def call(self, method: str, path: str, **kwargs):
        import httpx

        try:
            response = self.http.request(method, path, **kwargs)
        except httpx.HTTPError as err:
            server = self.http.base_url
            raise InputError(f"cannot reach the Kiln server at {server}: {err}") from None
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            raise InputError(f"the server refused ({response.status_code}): {detail}")
        return response

    def put_chunk(self, path: str, data: bytes) -> dict | None:
        """PUT one chunk; the upload's status, or None when the network or the server failed
        it (the caller asks for the status and sends what is missing again)."""
        import httpx

        headers = {
            "Content-Type": "application/octet-stream",
            "X-Chunk-SHA256": hashlib.sha256(data).hexdigest(),
        }
        try:
            response = self.http.put(path, content=data, headers=headers)
        except httpx.HTTPError:
            return None
        if response.status_code >= 500:
            return None
        if response.status_code >= 400:
            raise InputError(
                f"the server refused ({response.status_code}): {response.json()['detail']}"
            )
        return response.json()

    def download(self, path: str, target: Path) -> None:
        """Stream an artifact to `target` (following a redirect to presigned storage)."""
        with self.http.stream("GET", path, follow_redirects=True) as response:
            if response.status_code >= 400:
                response.read()
                raise InputError(f"the server refused ({response.status_code}): {response.text}")
            with target.open("wb") as out:
                for chunk in response.iter_bytes(1 << 20):
                    out.write(chunk)


def photo_files(paths: list[Path]) -> list[Path]:
    files: list[Path] = []
    for path in paths:
        if path.is_dir():
            files += sorted(p for p in path.iterdir() if p.is_file() and not p.name.startswith("."))
        elif path.is_file():
            files.append(path)
        else:
            raise InputError(f"{path} does not exist")
    if not files:
        raise InputError(f"no files in {', '.join(map(str, paths))}")
    return files


def file_sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as handle:
        while block := handle.read(1 << 20):
            digest.update(block)
    return digest.hexdigest()


def upload_file(client: Client, job_id: str, path: Path, sent: Callable[[int], None]) -> dict:
    """One file as a chunked upload, resuming one in progress for the same content; `sent`
    is told each chunk's bytes. Returns the stored file (name, size, sha256)."""
    body = {"name": path.name, "size": path.stat().st_size, "sha256": file_sha256(path)}
    upload = client.call("POST", f"/v1/jobs/{job_id}/uploads", json=body).json()
    base = upload["links"]["self"]
    sent(upload["received_bytes"])
    with path.open("rb") as handle:
        for _ in range(CHUNK_RETRIES):
            for index in upload["missing"]:
                handle.seek(index * upload["chunk_size"])
                data = handle.read(upload["chunk_size"])
                if client.put_chunk(f"{base}/chunks/{index}", data) is not None:
                    sent(len(data))
            upload = client.call("GET", base).json()  # what really arrived
            if not upload["missing"]:
                break
            time.sleep(1.0)
        else:
            missing = len(upload["missing"])
            raise InputError(f"{path.name}: {missing} chunk(s) did not arrive after retries")
    return client.call("POST", upload["links"]["complete"]).json()


def run_submit(args: argparse.Namespace) -> int:
    client = Client(args.server, args.key)
    files = photo_files(args.photos)
    body = {"method": args.method, "preset": args.preset, "overrides": args.overrides}
    if args.job:
        job = client.call("GET", f"/v1/jobs/{args.job}").json()
        if job["state"] != "uploading":
            raise InputError(f"job {job['id']} is {job['state']}: its upload is closed")
        held = {(f["name"], f["size"], f["sha256"]) for f in _files(client, job["id"])}
        files = [p for p in files if (p.name, p.stat().st_size, file_sha256(p)) not in held]
    else:
        job = client.call("POST", "/v1/jobs", json=body).json()
    err_console.print(
        f"job {job['id']}: uploading {len(files)} file(s); if this stops, run the same "
        f"command with --job {job['id']} to continue"
    )
    total = sum(path.stat().st_size for path in files) or 1
    with progress_bar("upload") as update:
        sent, done = 0, 0

        def count(size: int) -> None:
            nonlocal sent
            sent += size
            update(min(sent / total, 1.0), f"{done}/{len(files)} files, {sent / 2**20:.1f} MiB")

        for path in files:
            upload_file(client, job["id"], path, count)
            done += 1
            count(0)
    job = client.call("POST", f"/v1/jobs/{job['id']}/commit").json()
    if args.wait:
        job = _follow(client, job["id"])
    _report(job, args.json)
    return 0 if job["state"] != "failed" else 1


def _files(client: Client, job_id: str) -> list[dict]:
    return client.call("GET", f"/v1/jobs/{job_id}/files").json()


def _follow(client: Client, job_id: str) -> dict:
    with progress_bar("job") as update:
        while True:
            job = client.call("GET", f"/v1/jobs/{job_id}").json()
            update(job["percent"] / 100, f"{job['state']} {job['stage'] or ''}")
            if job["state"] in FINISHED:
                return job
            time.sleep(1.0)


def run_status(args: argparse.Namespace) -> int:
    job = Client(args.server, args.key).call("GET", f"/v1/jobs/{args.job}").json()
    _report(job, args.json)
    return 0


def run_fetch(args: argparse.Namespace) -> int:
    client = Client(args.server, args.key)
    artifacts = client.call("GET", f"/v1/jobs/{args.job}/artifacts").json()
    wanted = [a for a in artifacts if args.all or a["key"].startswith(("export/", "report/"))]
    for artifact in wanted:
        target = args.out / artifact["key"]
        target.parent.mkdir(parents=True, exist_ok=True)
        client.download(f"/v1/jobs/{args.job}/artifacts/{artifact['key']}", target)
        out_console.print(f"{target} ({artifact['size']:,} bytes)")
    return 0


def _report(job: dict, as_json: bool) -> None:
    if as_json:
        print(json.dumps(job))
        return
    line = f"job {job['id']}: {job['state']}"
    if job["stage"]:
        line += f", stage {job['stage']} {job['percent']:.0f} %"
    if job["error"]:
        line += f"; {job['error_stage'] or 'job'} failed: {job['error']}"
    out_console.print(line)

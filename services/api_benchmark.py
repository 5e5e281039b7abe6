"""`kiln bench api`: the REST API under load, over real HTTP on 127.0.0.1.

The API runs as `kiln serve` in a process of its own (a fresh data folder: SQLite and the
directory store), with a key from `kiln keys create`. Cases:
- `upload`: a photo set of `total_mb` MB (noise PNGs, stored uncompressed so that the bytes
  are the photos' size) sent as `kiln submit` sends it: one chunked upload per file, sha256 and
  decoding checked by the server. The peer is `copy`, the same bytes copied file by file to
  another folder of the same disk (`shutil.copyfile`, then fsync): what moving them costs
  without HTTP. The API's peak RSS (VmHWM) is read from /proc while it works.
- `status`: `clients` concurrent clients asking for one job's status for `seconds` seconds,
  each request as soon as its last answer came; p50 / p99 latency and requests per second.
  The peer is `/healthz` under the same load: the server's and the client's own overhead,
  without the database and the key check.
The load generator (asyncio + httpx) shares the machine's cores with the server, so the
latencies include its queueing; the ratios come from one run, so both sides pay it.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from PIL import Image

from services.cli.client import Client, upload_file
from workers.benchmark_process import machine

MB = 1 << 20
PHOTO_SIDE = 1024  # 3 MiB a photo as uncompressed RGB PNG


def benchmark_api(total_mb: int = 500, clients: int = 200, seconds: float = 20.0) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    with tempfile.TemporaryDirectory(prefix="kiln-bench-api-") as tmp:
        root = Path(tmp)
        photos = make_photo_set(root / "photos", total_mb)
        size = sum(p.stat().st_size for p in photos)
        rows = [copy_row(photos, root / "copy", size)]
        with ApiProcess(root / "data") as api:
            client = Client(api.url, api.key)
            job = client.call("POST", "/v1/jobs", json={"preset": "tiny"}).json()
            started = time.perf_counter()
            for path in photos:
                upload_file(client, job["id"], path, lambda _: None)
            upload_s = time.perf_counter() - started
            stored = len(client.call("GET", f"/v1/jobs/{job['id']}/files").json())
            rows.append(
                {
                    "case": "upload",
                    "impl": "kiln_chunked",
                    "files": stored,
                    "bytes": size,
                    "seconds": upload_s,
                    "mb_per_s": size / MB / upload_s,
                    "peak_rss_bytes": api.peak_rss_bytes(),
                }
            )
            headers = {"Authorization": f"Bearer {api.key}"}
            for impl, path in (("kiln", f"/v1/jobs/{job['id']}"), ("healthz", "/healthz")):
                row = asyncio.run(_load(api.url, path, headers, clients, seconds))
                rows.append({"case": "status", "impl": impl, "clients": clients, **row})
            rows[-2]["peak_rss_bytes"] = api.peak_rss_bytes()
    by = {(r["case"], r["impl"]): r for r in rows}
    upload, copy = by[("upload", "kiln_chunked")], by[("upload", "copy")]
    status, health = by[("status", "kiln")], by[("status", "healthz")]
    return {
        "bench": "api",
        "machine": machine(),
        "config": {
            "photo_set_mb": round(size / MB, 1),
            "photos": len(photos),
            "clients": clients,
            "seconds": seconds,
            "server": "kiln serve (one uvicorn worker), SQLite, directory store",
        },
        "rows": rows,
        "ratios": {
            "mb_per_s.upload.kiln_chunked_over_copy": upload["mb_per_s"] / copy["mb_per_s"],
            "p50_ms.status.kiln_over_healthz": status["p50_ms"] / health["p50_ms"],
            "p99_ms.status.kiln_over_healthz": status["p99_ms"] / health["p99_ms"],
            "peak_rss_bytes.upload.kiln_over_300MB": upload["peak_rss_bytes"] / (300 * MB),
        },
    }


def make_photo_set(folder: Path, total_mb: int) -> list[Path]:
    """Noise PNGs, PHOTO_SIDE square, stored without compression, `total_mb` MB in all."""
    folder.mkdir(parents=True)
    rng = np.random.default_rng(0)
    count = max(1, round(total_mb * MB / (PHOTO_SIDE * PHOTO_SIDE * 3)))
    paths = []
    for k in range(count):
        pixels = rng.integers(0, 256, (PHOTO_SIDE, PHOTO_SIDE, 3), dtype=np.uint8)
        path = folder / f"photo_{k:04d}.png"
        Image.fromarray(pixels).save(path, compress_level=0)
        paths.append(path)
    return paths


def copy_row(photos: list[Path], folder: Path, size: int) -> dict:
    folder.mkdir(parents=True)
    started = time.perf_counter()
    for path in photos:
        target = folder / path.name
        shutil.copyfile(path, target)
        with target.open("rb+") as handle:
            os.fsync(handle.fileno())
    seconds = time.perf_counter() - started
    return {
        "case": "upload",
        "impl": "copy",
        "files": len(photos),
        "bytes": size,
        "seconds": seconds,
        "mb_per_s": size / MB / seconds,
    }


async def _load(url: str, path: str, headers: dict, clients: int, seconds: float) -> dict:
    import httpx

    latencies: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=clients, max_keepalive_connections=clients)
    async with httpx.AsyncClient(
        base_url=url, headers=headers, limits=limits, timeout=30.0, trust_env=False
    ) as http:
        deadline = time.perf_counter() + seconds

        async def one_client() -> None:
            nonlocal errors
            while time.perf_counter() < deadline:
                started = time.perf_counter()
                try:
                    response = await http.get(path)
                    ok = response.status_code == 200
                except httpx.HTTPError:
                    ok = False
                latencies.append(time.perf_counter() - started)
                errors += not ok

        began = time.perf_counter()
        await asyncio.gather(*(one_client() for _ in range(clients)))
        elapsed = time.perf_counter() - began
    ms = np.asarray(latencies) * 1000
    return {
        "requests": len(ms),
        "errors": errors,
        "seconds": elapsed,
        "requests_per_s": len(ms) / elapsed,
        "p50_ms": float(np.percentile(ms, 50)),
        "p99_ms": float(np.percentile(ms, 99)),
    }


class ApiProcess:
    """`kiln serve` on a free port of 127.0.0.1 with its own data folder, and a key."""

    def __init__(self, data_dir: Path) -> None:
        self.env = {**os.environ, "KILN_DATA_DIR": str(data_dir)}

    def __enter__(self) -> ApiProcess:
        cli = [sys.executable, "-m", "services.cli.main"]
        made = subprocess.run(
            [*cli, "keys", "create", "--name", "bench"],
            env=self.env, capture_output=True, text=True, check=True,
        )  # fmt: skip
        self.key = made.stdout.strip().splitlines()[-1]
        with socket.socket() as probe:
            probe.bind(("127.0.0.1", 0))
            port = probe.getsockname()[1]
        self.url = f"http://127.0.0.1:{port}"
        self.process = subprocess.Popen(
            [*cli, "serve", "--port", str(port)],
            env=self.env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        self._wait_until_up()
        return self

    def __exit__(self, *exc) -> None:
        self.process.terminate()
        try:
            self.process.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()

    def peak_rss_bytes(self) -> int:
        """The server process's largest resident set so far (VmHWM)."""
        with open(f"/proc/{self.process.pid}/status") as status:
            for line in status:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) * 1024
        raise RuntimeError("no VmHWM in /proc status")

    def _wait_until_up(self) -> None:
        import httpx

        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                raise RuntimeError(f"kiln serve exited with {self.process.returncode}")
            try:
                if httpx.get(f"{self.url}/healthz", timeout=1.0, trust_env=False).is_success:
                    return
            except httpx.HTTPError:
                pass
            threading.Event().wait(0.1)
        raise RuntimeError(f"kiln serve did not answer at {self.url} in 60 s")

"""Lost workers on a real two-node Ray cluster (a head and a second node, both on 127.0.0.1)."""

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import ray

from pipeline.analytic_sdf import Torus
from pipeline.block_grid import BlockGrid
from workers.block_meshing import mesh_field

RAY = str(Path(sys.executable).with_name("ray"))
TORUS = Torus((0.0123, -0.0311, 0.0217), 1.1, 0.5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_cluster(port: int, head_options: tuple[str, ...] = ()) -> dict[str, str]:
    """`ray start` a head on `port` and a second node, both with one CPU on 127.0.0.1; the
    environment they ran in. Ray (2.61 on) requires token authentication by default: every
    process on this machine, the test's own clients too, uses the token in ~/.ray/auth_token,
    made here if no `ray.init()` has made it yet."""
    common = ["--num-cpus=1", "--disable-usage-stats", "--node-ip-address=127.0.0.1"]
    # The drivers and workers the cluster starts run this test's Python (its venv).
    path = f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"
    env = {**os.environ, "RAY_ADDRESS": "", "PATH": path}
    run = {"check": True, "capture_output": True, "env": env, "timeout": 120}
    subprocess.run([RAY, "get-auth-token", "--generate"], **run)
    subprocess.run([RAY, "start", "--head", f"--port={port}", *head_options, *common], **run)
    subprocess.run([RAY, "start", f"--address=127.0.0.1:{port}", *common], **run)
    return env


@pytest.fixture(scope="module")
def cluster(tmp_path_factory):
    port = free_port()
    try:
        start_cluster(port, ("--include-dashboard=false",))
        ray.init(address=f"127.0.0.1:{port}", log_to_driver=False)
        yield tmp_path_factory.mktemp("faults")
        ray.shutdown()
    finally:
        stop_cluster(port)


def stop_cluster(port: int, timeout_s: float = 30.0) -> None:
    """End this cluster's processes only: those whose command line names its GCS port. Not
    `ray stop`, which ends every Ray on the machine, the suite's other processes' among them.
    Their workers exit with their raylet."""
    marks = (f":{port} ", f"={port} ")  # the GCS address or port among its arguments

    def ours() -> list[int]:
        found = []
        for entry in Path("/proc").iterdir():
            if not entry.name.isdigit() or int(entry.name) == os.getpid():
                continue
            try:
                raw = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            command = raw.replace(b"\0", b" ").decode(errors="replace") + " "
            if "ray" in command and any(mark in command for mark in marks):
                found.append(int(entry.name))
        return found

    # `ray start` puts a node's processes in a process group of their own (not this one's):
    # ending the groups also ends the agents, whose command lines no longer name the port.
    groups = set()
    for pid in ours():
        with contextlib.suppress(ProcessLookupError):
            groups.add(os.getpgid(pid))
    groups.discard(os.getpgrp())
    # SIGTERM lets Ray's processes end cleanly; those still there after a few seconds (a
    # dashboard agent can take 15 s) get SIGKILL.
    for sig, wait_s in ((signal.SIGTERM, 3.0), (signal.SIGKILL, timeout_s)):
        for pid in ours():
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, sig)
        for group in groups:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(group, sig)
        deadline = time.monotonic() + wait_s
        while ours() and time.monotonic() < deadline:
            time.sleep(0.2)
    # `ray start --head` leaves the address of its cluster for any later bare `ray.init()`.
    current = Path("/tmp/ray/ray_current_cluster")
    with contextlib.suppress(OSError):
        if current.read_text().strip().endswith(f":{port}"):
            current.unlink()


@dataclass(frozen=True)
class DiesOnce:
    """The torus, except that the first process to evaluate a point near `trigger` dies
    (a lost worker: the node's process is gone, not an exception)."""

    marker: str
    trigger: tuple[float, float, float] = (1.6, 0.0, 0.0)

    def __call__(self, points):
        near = np.linalg.norm(points - np.asarray(self.trigger, np.float32), axis=1) < 0.2
        if near.any() and not os.path.exists(self.marker):
            Path(self.marker).touch()
            os._exit(1)
        return TORUS(points)


def test_the_cluster_has_two_nodes(cluster):
    assert len([n for n in ray.nodes() if n["Alive"]]) == 2


def test_a_killed_grid_worker_costs_a_retried_task_and_the_same_mesh(cluster):
    grid = BlockGrid(resolution=97, block_cells=16)
    want_v, want_f, _ = mesh_field(TORUS, grid)
    marker = cluster / "died"
    got_v, got_f, stats = mesh_field(DiesOnce(str(marker)), grid)
    assert marker.exists()  # a worker did die
    assert np.array_equal(got_v, want_v) and np.array_equal(got_f, want_f)
    assert len(stats.worker_peak_rss) >= 2  # the tasks ran in more than one worker process

"""What every `kiln bench` shares: machine facts, memory readings, a case in a fresh process.

Each benchmark case runs as `python -m <module> ARGS...` in its own process and prints one
JSON object as its last line of stdout, so its peak RSS is its own.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import subprocess
import sys


def machine() -> dict:
    return {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "cpus": os.cpu_count(),
    }


def rss_bytes() -> int:
    """This process's resident set now."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def peak_rss_bytes() -> int:
    """This process's largest resident set so far."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def run_case(module: str, args: list[str], timeout_s: float, env: dict | None = None) -> dict:
    """Run `python -m module args...` and return the JSON object it printed last."""
    command = [sys.executable, "-m", module, *args]
    done = subprocess.run(
        command, capture_output=True, text=True, timeout=timeout_s, check=False, env=env
    )
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{done.stderr[-3000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def start_ray_workers(count: int, module: str) -> dict[int, int]:
    """Bring up `count` Ray worker processes (tasks that overlap in time), each having
    imported `module` as the real tasks will, before a case starts its clock; {pid: RSS}."""
    import importlib
    import time

    import ray

    @ray.remote(num_cpus=1)
    def rss(pause: float) -> tuple[int, int]:
        importlib.import_module(module)
        time.sleep(pause)
        return os.getpid(), rss_bytes()

    return dict(ray.get([rss.remote(1.0) for _ in range(count)]))

"""malloc on huge pages: how `variables` merges with a caller's own tunables, that this glibc
reads the tunable, and that a job's Ray workers start with it (through the runtime_env alone,
in a driver process that never set it itself)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from workers import huge_pages

ROOT = Path(__file__).resolve().parents[2]
LOADER = "/lib64/ld-linux-x86-64.so.2"


def test_the_tunable_is_added_to_a_callers_own_and_never_twice():
    assert huge_pages.variables({}) == {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}
    own = {"GLIBC_TUNABLES": "glibc.malloc.arena_max=2"}
    assert huge_pages.enable(own) == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    assert huge_pages.enable(own) == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1"
    off = {"GLIBC_TUNABLES": "glibc.malloc.hugetlb=0"}
    assert huge_pages.variables(off) == off  # a caller who turned it off keeps it off


def test_this_glibc_reads_the_tunable():
    listing = subprocess.run(
        [LOADER, "--list-tunables"],
        env=huge_pages.variables({}),
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert "glibc.malloc.hugetlb: 0x1" in listing


DRIVER = """
import json, os, ray
from workers.job_driver import connect_ray

assert "GLIBC_TUNABLES" not in os.environ  # only the runtime_env can give it to the workers


@ray.remote
def tunables():
    # The environment the worker was started with: glibc reads it then, not later.
    started = open("/proc/self/environ", "rb").read().decode().split(chr(0))
    return [entry for entry in started if entry.startswith("GLIBC_TUNABLES=")]


connect_ray()
print(json.dumps(ray.get(tunables.remote())))
ray.shutdown()
"""


def test_a_jobs_ray_workers_start_with_huge_pages():
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", "RAY_ADDRESS")}
    env["PYTHONPATH"] = str(ROOT)
    run = subprocess.run(
        [sys.executable, "-c", DRIVER], env=env, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr[-3000:]
    started_with = json.loads(run.stdout.strip().splitlines()[-1])
    assert started_with == ["GLIBC_TUNABLES=glibc.malloc.hugetlb=1"]

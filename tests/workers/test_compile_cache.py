"""The persistent JAX compilation cache: where `enable` puts it, that it leaves a caller's own
settings alone, and that a job's Ray workers really write to it (through the setup hook alone,
in a driver process that never enabled it itself)."""

import json
import os
import subprocess
import sys
from pathlib import Path

from workers import compile_cache

ROOT = Path(__file__).resolve().parents[2]


def test_the_default_is_a_bounded_cache_under_the_users_cache_folder(tmp_path):
    environ = {"XDG_CACHE_HOME": str(tmp_path)}
    assert compile_cache.enable(environ) == str(tmp_path / "kiln" / "jax")
    assert environ["JAX_COMPILATION_CACHE_DIR"] == str(tmp_path / "kiln" / "jax")
    assert int(environ["JAX_COMPILATION_CACHE_MAX_SIZE"]) == 2 * 1024**3
    assert environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] == "0"


def test_the_setting_moves_it_or_turns_it_off():
    environ = {"KILN_JAX_CACHE_DIR": "/srv/cache"}
    assert compile_cache.enable(environ) == "/srv/cache"
    assert environ["JAX_COMPILATION_CACHE_DIR"] == "/srv/cache"
    off = {"KILN_JAX_CACHE_DIR": ""}
    assert compile_cache.enable(off) is None
    assert off == {"KILN_JAX_CACHE_DIR": ""}


def test_a_cache_jax_was_given_directly_is_kept_as_it_is():
    environ = {"JAX_COMPILATION_CACHE_DIR": "/mine", "KILN_JAX_CACHE_DIR": "/other"}
    assert compile_cache.enable(environ) == "/mine"
    assert environ == {"JAX_COMPILATION_CACHE_DIR": "/mine", "KILN_JAX_CACHE_DIR": "/other"}


DRIVER = """
import json, os, ray
from workers.job_driver import connect_ray

assert "JAX_COMPILATION_CACHE_DIR" not in os.environ  # only the hook can set it


@ray.remote
def compile_something():
    import jax
    jax.jit(lambda x: x * 2 + 1)(1.0).block_until_ready()
    return os.environ.get("JAX_COMPILATION_CACHE_DIR")


connect_ray()
print(json.dumps(ray.get(compile_something.remote())))
ray.shutdown()
"""


def test_a_jobs_ray_workers_compile_into_the_cache(tmp_path):
    cache = tmp_path / "cache"
    env = {k: v for k, v in os.environ.items() if not k.startswith(("JAX_", "RAY_ADDRESS"))}
    env |= {"KILN_JAX_CACHE_DIR": str(cache), "PYTHONPATH": str(ROOT)}
    run = subprocess.run(
        [sys.executable, "-c", DRIVER], env=env, capture_output=True, text=True, timeout=120
    )
    assert run.returncode == 0, run.stderr[-3000:]
    assert json.loads(run.stdout.strip().splitlines()[-1]) == str(cache)
    assert any(cache.iterdir())  # the worker's compilation was written

"""Kiln's persistent JAX compilation cache: compiled XLA programs kept on disk between processes.

Every stage runs in a fresh Ray worker and every job's driver in a fresh process, so without a
cache each one compiles its programs again, also those an earlier stage or an earlier job at the
same preset compiled already; on 2 CPU cores that is tens of seconds per stage. JAX's own cache
is keyed by the program, the compiler flags and the JAX version, so a stale entry is never used.

`enable(environ)` fills in JAX's environment variables, which every child process inherits (the
local Ray's workers, the drivers the dispatcher starts): the directory from KILN_JAX_CACHE_DIR
(default `$XDG_CACHE_HOME/kiln/jax`, else `~/.cache/kiln/jax`; an empty value turns the cache
off), bounded to 2 GiB (least recently used entries go first), every compilation kept. An
environment that sets JAX_COMPILATION_CACHE_DIR itself keeps its own settings. A cluster's
workers do not descend from the process that starts a job, so the job driver also names
`enable` as Ray's `worker_process_setup_hook`: each worker then applies it under its own
node's environment (a cache per node).
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping
from pathlib import Path

MAX_BYTES = 2 * 1024**3
SETTING = "KILN_JAX_CACHE_DIR"


def variables(directory: str) -> dict[str, str]:
    """JAX's environment variables for a cache in `directory`."""
    return {
        "JAX_COMPILATION_CACHE_DIR": directory,
        "JAX_COMPILATION_CACHE_MAX_SIZE": str(MAX_BYTES),
        # Every compilation, not only those over JAX's default 1 s: a job's many small ones
        # add up.
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }


def directory_for(environ: MutableMapping[str, str]) -> str | None:
    """Where the cache goes under `environ`'s settings (None: off)."""
    if SETTING in environ:
        return environ[SETTING] or None
    base = environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return str(Path(base) / "kiln" / "jax")


def enable(environ: MutableMapping[str, str] | None = None) -> str | None:
    """Turn the cache on for this process and its children; returns its directory (None: off).

    Call it before JAX is imported: JAX reads these variables once, at import.
    """
    environ = os.environ if environ is None else environ
    if "JAX_COMPILATION_CACHE_DIR" in environ:
        return environ["JAX_COMPILATION_CACHE_DIR"] or None
    directory = directory_for(environ)
    if directory is not None:
        for name, value in variables(directory).items():
            environ.setdefault(name, value)
    return directory

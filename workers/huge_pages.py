"""glibc's malloc on transparent huge pages for Kiln's compute processes.

XLA on CPU allocates a step's temporaries (hundreds of MB per field-training step at `preview`)
afresh every step, and glibc hands blocks that large back to the kernel when they are freed, so
every step faults its memory in again, 4 KiB at a time: on 2 cores a field step spent ~25 % of
its CPU time in the kernel (~170,000 page faults a second). glibc >= 2.35's tunable
`glibc.malloc.hugetlb=1` makes malloc ask for transparent huge pages (madvise), 2 MiB a fault:
measured at `preview`, a field step went from 0.40-0.43 s to 0.30-0.31 s and the faults fell 16x.
Older glibc ignores the tunable, and a kernel with THP off ignores the advice; either way
nothing breaks.

glibc reads GLIBC_TUNABLES once, when a process starts. A job's workers, local or on a cluster,
get it from `variables(environ)` through the job's Ray `runtime_env` (`job_driver.connect_ray`),
whose `env_vars` apply when a worker process starts. `enable(environ)` sets it for the children
of the calling process: the CLI calls it for what it starts outside a job (the benchmarks' own
Ray and processes). A GLIBC_TUNABLES the environment already has is kept, the tunable appended
unless it names hugetlb itself.
"""

from __future__ import annotations

import os
from collections.abc import MutableMapping

NAME = "GLIBC_TUNABLES"
TUNABLE = "glibc.malloc.hugetlb"


def variables(environ: MutableMapping[str, str] | None = None) -> dict[str, str]:
    """{"GLIBC_TUNABLES": ...}: `environ`'s own tunables with huge pages added."""
    environ = os.environ if environ is None else environ
    current = environ.get(NAME, "")
    if TUNABLE in current:
        return {NAME: current}
    return {NAME: ":".join(filter(None, [current, f"{TUNABLE}=1"]))}


def enable(environ: MutableMapping[str, str] | None = None) -> str:
    """Set GLIBC_TUNABLES for the processes started from here on; returns its value."""
    environ = os.environ if environ is None else environ
    environ.update(variables(environ))
    return environ[NAME]

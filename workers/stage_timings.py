"""The per-stage time table: what each stage cost, beside BOG's Table 10 reference hours.

Each stage's task measures itself (`task_meter`): wall seconds, CPU seconds (user + system, of
the task's process and the children it waited for), GPU seconds (wall seconds times the GPUs
Ray gave the task: allocated, not utilised; 0 on CPU), and peak memory (the largest resident
set of the task's process or its children, from `resource.getrusage`; stage tasks run in a
fresh worker process each, so this is the stage's own peak). The driver adds tasks and
retries and assembles `report/timings.json`:

    {
      "schema": 1, "job_id": str, "method": str, "preset": str,
      "status": "succeeded" | "failed",
      "run_wall_s": float,            # this run of the job, scheduling and checks included
      "stages": [{
        "stage": str,
        "status": "ran" | "cached" | "failed" | "not run" | "blocked" | "not built",
        "note": str,                  # e.g. "cameras from transforms.json"; "" if none
        "wall_s", "cpu_s", "gpu_s": float | null,   # seconds; null where the stage has not run
        "peak_rss_bytes": int | null,
        "tasks", "retries": int | null,
        "share": float | null,        # of the stages' total wall seconds; the shares sum to 1
        "figures": dict | null,       # the stage's own figures (from its done.json)
        "reference": [{"label": str, "hours": float}],   # BOG Table 10 rows for this stage
        "reference_hours": float | null
      }, ...],
      "total": {"wall_s", "cpu_s", "gpu_s": float, "peak_rss_bytes", "tasks", "retries": int,
                "share": 1.0, "reference_hours": 60.1},
      "reference_source": str
    }

A cached stage reports the timings recorded when it ran (from its `done.json`), so the table is
always the cost of producing the job's outputs; `run_wall_s` is what this run took.
`format_rows` and `format_notes` turn the table into strings for display; the CLI renders them.
"""

from __future__ import annotations

import resource
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

SCHEMA = 1

REFERENCE_SOURCE = "BOG (Reiser et al. 2024) Table 10, hours on 8 x V100 unless noted"
REFERENCE_TOTAL_HOURS = 60.1

# BOG Table 10, row by row (hours).
ZIP_NERF = ("Zip-NeRF optimisation", 2.4)
BOG_OPTIMISATION = ("BOG optimisation", 7.1)
VOLUMETRIC_FUSION = ("volumetric fusion (one GPU)", 20.7)
SIMPLIFICATION = ("simplification (CPU)", 3.7)
APPEARANCE = ("mesh appearance optimisation", 26.2)

# Which Table 10 rows each stage stands beside. BOG trains a Zip-NeRF (its `proposal` stage)
# before its own field; BakedSDF trains its proposals jointly with the field, so both rows
# stand beside `field`.
_COMMON = {"mesh": (VOLUMETRIC_FUSION,), "simplify": (SIMPLIFICATION,), "appearance": (APPEARANCE,)}
REFERENCE: dict[str, dict[str, tuple[tuple[str, float], ...]]] = {
    "bakedsdf": {"field": (ZIP_NERF, BOG_OPTIMISATION), **_COMMON},
    "bog": {"proposal": (ZIP_NERF,), "field": (BOG_OPTIMISATION,), **_COMMON},
}

_NUMBERS = ("wall_s", "cpu_s", "gpu_s", "peak_rss_bytes", "tasks", "retries")
HEADERS = (
    "stage",
    "status",
    "wall",
    "CPU",
    "GPU",
    "tasks",
    "retries",
    "peak mem",
    "share",
    "BOG h",
)


@contextmanager
def task_meter(gpus: float = 0.0) -> Iterator[dict[str, Any]]:
    """Measure the enclosed work in this process; the yielded dict is filled in on exit with
    wall_s, cpu_s, gpu_s (wall_s * `gpus`) and peak_rss_bytes."""
    measured: dict[str, Any] = {}
    before = _cpu_seconds()
    start = time.perf_counter()
    try:
        yield measured
    finally:
        wall = time.perf_counter() - start
        measured.update(
            wall_s=wall,
            cpu_s=_cpu_seconds() - before,
            gpu_s=wall * gpus,
            peak_rss_bytes=peak_rss_bytes(),
        )


def peak_rss_bytes() -> int:
    """Peak resident memory of this process or any child it has waited for, in bytes."""
    scale = 1 if sys.platform == "darwin" else 1024  # ru_maxrss: bytes on macOS, KiB on Linux
    own = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    children = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss
    return int(max(own, children) * scale)


def _cpu_seconds() -> float:
    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        usage = resource.getrusage(who)
        total += usage.ru_utime + usage.ru_stime
    return total


def reference_for(method: str, stage: str) -> tuple[tuple[str, float], ...]:
    """The BOG Table 10 rows (label, hours) that stand beside `stage` of `method`."""
    return REFERENCE.get(method, {}).get(stage, ())


def stage_row(
    method: str, stage: str, status: str, timings: dict[str, Any] | None, note: str = ""
) -> dict[str, Any]:
    """One row of the table; `timings` None (a stage that has not run) leaves numbers null."""
    reference = reference_for(method, stage)
    row: dict[str, Any] = {"stage": stage, "status": status, "note": note}
    row.update({name: timings.get(name) if timings else None for name in _NUMBERS})
    row["share"] = None
    row["reference"] = [{"label": label, "hours": hours} for label, hours in reference]
    row["reference_hours"] = round(sum(h for _, h in reference), 6) if reference else None
    return row


def build_timings(
    *,
    job_id: str,
    method: str,
    preset: str,
    status: str,
    run_wall_s: float,
    rows: list[dict[str, Any]],
) -> dict[str, Any]:
    """The `report/timings.json` object: rows with their shares, and the total."""
    measured = [row for row in rows if row["wall_s"] is not None]
    total_wall = sum(row["wall_s"] for row in measured)
    rows = [
        {**row, "share": (row["wall_s"] / total_wall if total_wall > 0 else 0.0)}
        if row["wall_s"] is not None
        else row
        for row in rows
    ]
    total = {
        "wall_s": total_wall,
        "cpu_s": sum(row["cpu_s"] for row in measured),
        "gpu_s": sum(row["gpu_s"] for row in measured),
        "peak_rss_bytes": max((row["peak_rss_bytes"] for row in measured), default=0),
        "tasks": sum(row["tasks"] for row in measured),
        "retries": sum(row["retries"] for row in measured),
        "share": 1.0,
        "reference_hours": REFERENCE_TOTAL_HOURS,
    }
    return {
        "schema": SCHEMA,
        "job_id": job_id,
        "method": method,
        "preset": preset,
        "status": status,
        "run_wall_s": run_wall_s,
        "stages": rows,
        "total": total,
        "reference_source": REFERENCE_SOURCE,
    }


def format_rows(timings: dict[str, Any]) -> list[tuple[str, ...]]:
    """The table as strings, one tuple per stage and a last one for the total (see HEADERS);
    narrow enough for 80 columns. `format_notes` gives what goes under it."""
    lines = [_format_row(row) for row in timings["stages"]]
    lines.append(_format_row({"stage": "total", "status": timings["status"], **timings["total"]}))
    return lines


def format_notes(timings: dict[str, Any]) -> list[str]:
    """Lines for under the table: each stage's note, then what the BOG hours stand for."""
    notes = [f"{row['stage']}: {row['note']}" for row in timings["stages"] if row.get("note")]
    beside = [
        f"{row['stage']} = " + " + ".join(f"{r['label']} {r['hours']}" for r in row["reference"])
        for row in timings["stages"]
        if row["reference"]
    ]
    total = f"total {REFERENCE_TOTAL_HOURS}"
    notes.append(f"BOG h: {timings['reference_source']}; " + "; ".join([*beside, total]))
    return notes


def _format_row(row: dict[str, Any]) -> tuple[str, ...]:
    return (
        row["stage"],
        row["status"],
        format_seconds(row["wall_s"]),
        format_seconds(row["cpu_s"]),
        format_seconds(row["gpu_s"]),
        _format_count(row["tasks"]),
        _format_count(row["retries"]),
        format_bytes(row["peak_rss_bytes"]),
        "-" if row["share"] is None else f"{100 * row['share']:.1f} %",
        "-" if row["reference_hours"] is None else f"{row['reference_hours']:.1f}",
    )


def format_seconds(seconds: float | None) -> str:
    """At most 6 characters: `12.3 s` below 100 s, `12.3 m` below 100 min, else `12.3 h`;
    `-` for None."""
    if seconds is None:
        return "-"
    if seconds < 100:
        return f"{seconds:.1f} s"
    if seconds < 6000:
        return f"{seconds / 60:.1f} m"
    return f"{seconds / 3600:.1f} h"


def format_bytes(size: int | None) -> str:
    """`512 MiB`, `1.5 GiB`; `-` for None."""
    if size is None:
        return "-"
    if size < 1 << 30:
        return f"{size / (1 << 20):.0f} MiB"
    return f"{size / (1 << 30):.1f} GiB"


def _format_count(count: int | None) -> str:
    return "-" if count is None else str(count)

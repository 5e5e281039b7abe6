"""`kiln bench mesh`: block marching cubes on 2 Ray workers against skimage on the dense grid.

The field is an exact torus SDF (pipeline/analytic_sdf.py) on the [-2, 2]^3 grid, so both
implementations see the same values and must give the same surface. Every case runs in a fresh
Python process, so its peak RSS is its own:
- `kiln`: a local Ray with 2 CPUs; the figures are the driver's wall seconds (Ray already
  started, its 2 workers already up) and the peak RSS of the driver plus both workers
  (Ray's own raylet / GCS processes are not counted: they are there before any job).
- `skimage`: the dense R^3 float32 grid filled slab by slab, then
  `skimage.measure.marching_cubes` (Lewiner) on it.
`working_set_bytes` is peak RSS minus the RSS of the same processes just before the work (the
interpreter, numpy, Ray's client): what the algorithm itself needs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from pipeline.analytic_sdf import Torus
from pipeline.block_grid import BlockGrid
from workers.benchmark_process import (
    machine,
    peak_rss_bytes,
    rss_bytes,
    run_case,
    start_ray_workers,
)

FIELD = Torus((0.0123, -0.0311, 0.0217), 1.1, 0.5)
BLOCK_CELLS = 64
DENSE_MAX = 512


def benchmark_mesh(resolutions=(256, 512, 1024, 2048), dense_max: int = DENSE_MAX) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    rows = []
    for resolution in resolutions:
        rows.append(_run_case("kiln", resolution))
        if resolution <= dense_max:
            rows.append(_run_case("skimage", resolution))
    ratios = {}
    for resolution in resolutions:
        by_impl = {r["impl"]: r for r in rows if r["case"] == str(resolution)}
        if "skimage" in by_impl:
            for figure in ("seconds", "peak_rss_bytes", "working_set_bytes"):
                ratios[f"{figure}.{resolution}.kiln_over_skimage"] = (
                    by_impl["kiln"][figure] / by_impl["skimage"][figure]
                )
    return {
        "bench": "mesh",
        "machine": machine(),
        "config": {
            "field": repr(FIELD),
            "grid": "[-2, 2]^3, R points per axis",
            "block_cells": BLOCK_CELLS,
            "ray_workers": 2,
            "dense_max": dense_max,
        },
        "rows": rows,
        "ratios": ratios,
    }


def _run_case(impl: str, resolution: int) -> dict:
    return run_case("workers.mesh_benchmark", [impl, str(resolution)], timeout_s=3600)


def _kiln_case(resolution: int) -> dict:
    import ray

    from workers.block_meshing import mesh_field

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    worker_baseline = start_ray_workers(2, "workers.block_meshing")
    grid = BlockGrid(resolution, BLOCK_CELLS)
    driver_baseline = rss_bytes()
    start = time.perf_counter()
    vertices, faces, stats = mesh_field(FIELD, grid)
    seconds = time.perf_counter() - start
    driver_peak, worker_peak = peak_rss_bytes(), stats.worker_peak_rss
    workers_growth = sum(worker_peak[pid] - worker_baseline.get(pid, 0) for pid in worker_peak)
    ray.shutdown()
    figures = stats.as_dict() | {
        "driver_working_set_bytes": driver_peak - driver_baseline,
        "workers_working_set_bytes": workers_growth,
    }
    figures.pop("wall_seconds")
    peak = driver_peak + sum(worker_peak.values())
    working_set = driver_peak - driver_baseline + workers_growth
    return _row("kiln", resolution, seconds, peak, working_set, vertices, faces) | figures


def _skimage_case(resolution: int) -> dict:
    from skimage.measure import marching_cubes

    grid = BlockGrid(resolution, BLOCK_CELLS)
    baseline = rss_bytes()
    start = time.perf_counter()
    values = np.empty((resolution,) * 3, np.float32)
    jk = np.stack(np.meshgrid(np.arange(resolution), np.arange(resolution), indexing="ij"), -1)
    for i in range(resolution):
        index = np.concatenate([np.full(jk.shape[:-1] + (1,), i), jk], -1)
        values[i] = FIELD(grid.coords(index).reshape(-1, 3)).reshape(resolution, resolution)
    vertices, faces, _, _ = marching_cubes(values, 0.0)
    seconds = time.perf_counter() - start
    peak = peak_rss_bytes()
    return _row("skimage", resolution, seconds, peak, peak - baseline, vertices, faces) | {
        "points_evaluated": resolution**3
    }


def _row(impl, resolution, seconds, peak, working_set, vertices, faces) -> dict:
    return {
        "case": str(resolution),
        "impl": impl,
        "seconds": seconds,
        "peak_rss_bytes": int(peak),
        "working_set_bytes": int(working_set),
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one case of kiln bench mesh (prints JSON)")
    parser.add_argument("impl", choices=("kiln", "skimage"))
    parser.add_argument("resolution", type=int)
    args = parser.parse_args(argv)
    case = _kiln_case if args.impl == "kiln" else _skimage_case
    print(json.dumps(case(args.resolution)))
    return 0


if __name__ == "__main__":
    sys.exit(main())

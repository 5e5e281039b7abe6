"""`kiln bench field`: field-training throughput on one process, two gloo processes, two devices.

Every case runs the same jitted training step (pipeline.distributed_training) on the same
batches, in fresh processes on 127.0.0.1, so the cases differ only in how the batch is split:
- `1_process`: one process, one device;
- `2_processes_gloo`: two processes joined by `jax.distributed` (gloo collectives on CPU), each
  with half of every batch;
- `2_local_devices`: one process whose CPU is split into two XLA devices
  (`--xla_force_host_platform_device_count=2`), or its two GPUs.
Throughput is measured over the steps after the first (which compiles). Scaling efficiency is
throughput over (workers x the one-process throughput): 1.0 is perfect scaling. Workers that
share the same cores (two processes on a 2-core machine) cannot exceed 1 / workers.
"""

from __future__ import annotations

import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

from pipeline.config import FieldConfig
from pipeline.distributed_training import launch_local

CASES = {"1_process": (1, 1), "2_processes_gloo": (2, 1), "2_local_devices": (1, 2)}


def synthetic_batches(config: FieldConfig, steps: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Rays from cameras on a sphere of radius 2.5 towards the unit ball, random colours."""
    rng = np.random.default_rng(seed)
    shape = (steps, config.batch_rays, 3)
    origins = rng.normal(size=shape)
    origins *= 2.5 / np.linalg.norm(origins, axis=-1, keepdims=True)
    targets = rng.uniform(-0.7, 0.7, size=shape)
    dirs = targets - origins
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    rgb = rng.uniform(size=shape)
    return {
        k: v.astype(np.float32) for k, v in (("origins", origins), ("dirs", dirs), ("rgb", rgb))
    }


def benchmark_field(config: FieldConfig, steps: int = 6, timeout_s: float = 900) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    if steps < 2:
        raise ValueError("the field benchmark needs at least 2 steps (the first compiles)")
    samples_per_ray = sum(config.proposal_samples) + config.final_samples
    rows, device_kind = [], None
    with tempfile.TemporaryDirectory(prefix="kiln-bench-field-") as tmp:
        folder = Path(tmp)
        (folder / "config.json").write_text(config.model_dump_json())
        np.savez(folder / "batches.npz", **synthetic_batches(config, steps))
        for case, (processes, devices) in CASES.items():
            reports = launch_local(
                processes,
                devices,
                folder / "config.json",
                folder / "batches.npz",
                timeout_s=timeout_s,
            )
            device_kind = reports[0]["device_kind"]
            # A step ends when the slowest process finishes it.
            per_step = np.max([r["step_seconds"][1:] for r in reports], axis=0)
            seconds = float(np.median(per_step))
            rows.append(
                {
                    "case": case,
                    "impl": "kiln",
                    "workers": processes * devices,
                    "seconds": seconds,
                    "compile_seconds": float(max(r["step_seconds"][0] for r in reports)),
                    "rays_per_s": config.batch_rays / seconds,
                    "samples_per_s": config.batch_rays * samples_per_ray / seconds,
                    "peak_rss_bytes": int(max(r["peak_rss_bytes"] for r in reports)),
                }
            )
    return {
        "bench": "field",
        "machine": {**_machine(), "device_kind": device_kind},
        "config": {
            "steps": steps,
            "batch_rays": config.batch_rays,
            "samples_per_ray": samples_per_ray,
            "grid": config.grid.model_dump(),
        },
        "rows": rows,
        "ratios": _ratios(rows),
    }


def _ratios(rows: list[dict]) -> dict:
    base = next(r for r in rows if r["case"] == "1_process")
    ratios = {}
    for row in rows:
        if row is base:
            continue
        speedup = row["rays_per_s"] / base["rays_per_s"]
        ratios[f"rays_per_s.{row['case']}.kiln_over_1_process"] = speedup
        ratios[f"scaling_efficiency.{row['case']}"] = speedup / row["workers"]
    return ratios


def _machine() -> dict:
    return {
        "platform": platform.platform(),
        "cpus": os.cpu_count(),
        "python": sys.version.split()[0],
    }

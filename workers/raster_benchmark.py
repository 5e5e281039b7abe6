"""`kiln bench raster`: rays per second of the rasteriser on 1 and on 2 Ray workers.

A closed bumpy sphere (pipeline/analytic_sdf.BumpySphere) of about 1M faces, seen by `views`
640x480 cameras on a ring around it, each pixel centre one ray (pipeline/rasteriser.py):
- `kiln` on a local Ray with 1 CPU and with 2 CPUs: workers/rasterisation.rasterise_on_ray,
  its workers already up; each worker builds the Embree scene once (counted);
- `embreex`: the peer, one `scene.run(origins, dirs, output=1)` per view in one process on one
  thread with the rays made beforehand: Embree's own speed, without Kiln's ray generation,
  barycentrics, depth or Ray.
Each case runs in a fresh process; the mesh is made once and handed over in a scratch file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.analytic_sdf import BumpySphere
from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera, look_at
from workers.benchmark_process import machine, peak_rss_bytes, run_case, start_ray_workers

FIELD = BumpySphere()
WIDTH, HEIGHT = 640, 480


def benchmark_raster(resolution: int = 420, views: int = 48) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    with tempfile.TemporaryDirectory(prefix="kiln-bench-raster-") as tmp:
        source = Path(tmp) / "mesh.npz"
        made = run_case(__name__, ["mesh", str(resolution), str(source)], timeout_s=1800)
        rows = [
            run_case(__name__, [impl, str(source), str(views), str(workers)], timeout_s=1800)
            for impl, workers in (("embreex", 1), ("kiln", 1), ("kiln", 2))
        ]
    by_case = {(r["impl"], r["case"]): r for r in rows}
    peer = by_case[("embreex", "1_worker")]["rays_per_s"]
    ratios = {
        f"rays_per_s.{case}.kiln_over_embreex": by_case[("kiln", case)]["rays_per_s"] / peer
        for case in ("1_worker", "2_workers")
    }
    ratios["rays_per_s.2_workers.kiln_over_kiln_1_worker"] = (
        by_case[("kiln", "2_workers")]["rays_per_s"] / by_case[("kiln", "1_worker")]["rays_per_s"]
    )
    return {
        "bench": "raster",
        "machine": machine(),
        "config": {
            "mesh": repr(FIELD),
            "faces": made["faces"],
            "image": f"{WIDTH}x{HEIGHT}",
            "views": views,
        },
        "rows": rows,
        "ratios": ratios,
    }


def ring_cameras(views: int) -> list[Camera]:
    """`views` cameras on a ring of radius 3 around the origin, 60 degrees across."""
    focal = WIDTH / 2 / np.tan(np.radians(30))
    angles = np.linspace(0.0, 2 * np.pi, views, endpoint=False)
    return [
        Camera(
            focal, focal, WIDTH / 2, HEIGHT / 2, WIDTH, HEIGHT,
            look_at((3 * np.cos(a), 3 * np.sin(a), 0.6 * np.sin(3 * a)), (0.0, 0.0, 0.0)),
        )
        for a in angles
    ]  # fmt: skip


def covered(_: int, raster) -> int:
    """The benchmark's `reduce`: how many pixels the view covers (a check that work was done)."""
    return int(raster.covered.sum())


def _row(impl: str, workers: int, seconds: float, rays: int, covered_pixels: int) -> dict:
    return {
        "case": "1_worker" if workers == 1 else f"{workers}_workers",
        "impl": impl,
        "seconds": seconds,
        "rays": rays,
        "rays_per_s": rays / seconds,
        "covered_pixels": covered_pixels,
        "peak_rss_bytes": peak_rss_bytes(),
    }


# --- cases, each in a fresh process ---------------------------------------------------------


def _mesh_case(resolution: int, path: Path) -> dict:
    import ray

    from workers.block_meshing import mesh_field

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    grid = BlockGrid(resolution, 64, -1.3, 1.3)
    vertices, faces, _ = mesh_field(FIELD, grid, lipschitz=2.0)
    ray.shutdown()
    np.savez(path, vertices=grid.coords(vertices).astype(np.float32), faces=faces)
    return {"faces": int(len(faces))}


def _kiln_case(path: Path, views: int, workers: int) -> dict:
    import ray

    from workers.rasterisation import rasterise_on_ray

    with np.load(path) as data:
        vertices, faces = data["vertices"], data["faces"]
    cameras = ring_cameras(views)
    ray.init(address="local", num_cpus=workers, include_dashboard=False, log_to_driver=False)
    start_ray_workers(workers, "workers.rasterisation")
    start = time.perf_counter()
    counts, _ = rasterise_on_ray(vertices, faces, cameras, reduce=covered, views_per_task=1)
    seconds = time.perf_counter() - start
    ray.shutdown()
    return _row("kiln", workers, seconds, views * WIDTH * HEIGHT, sum(counts))


def _embreex_case(path: Path, views: int, _: int) -> dict:
    from embreex import rtcore_scene
    from embreex.mesh_construction import TriangleMesh

    from pipeline.rays import camera_rays

    with np.load(path) as data:
        vertices, faces = data["vertices"], data["faces"]
    rays = [camera_rays(c) for c in ring_cameras(views)]
    rays = [(np.float32(o).reshape(-1, 3), np.float32(d).reshape(-1, 3)) for o, d in rays]
    start = time.perf_counter()
    scene = rtcore_scene.EmbreeScene()
    TriangleMesh(scene, vertices, faces)
    hits = sum(int((scene.run(o, d, output=1)["primID"] >= 0).sum()) for o, d in rays)
    seconds = time.perf_counter() - start
    return _row("embreex", 1, seconds, views * WIDTH * HEIGHT, hits)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one case of kiln bench raster (prints JSON)")
    parser.add_argument("case", choices=("mesh", "kiln", "embreex"))
    parser.add_argument("args", nargs="+")
    args = parser.parse_args(argv)
    if args.case == "mesh":
        result = _mesh_case(int(args.args[0]), Path(args.args[1]))
    else:
        case = _kiln_case if args.case == "kiln" else _embreex_case
        result = case(Path(args.args[0]), int(args.args[1]), int(args.args[2]))
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

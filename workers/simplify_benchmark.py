"""`kiln bench simplify`: sharded quadric simplification on 2 Ray workers against one call.

The input is a closed bumpy sphere (pipeline/analytic_sdf.BumpySphere) meshed by Kiln's block
marching cubes at `resolution` points per axis over [-1.3, 1.3]^3 (about 3.6M faces at the
default 800), decimated to `ratio` of its faces by:
- `kiln`: workers/sharded_simplification.simplify_on_ray on a local Ray with 2 CPUs (its
  workers already up), chunks of at most 1M faces, seams held fixed;
- `fast_simplification`: one `fast_simplification.simplify` call on the whole mesh;
- `pymeshlab`: MeshLab's quadric edge collapse decimation (the `bench` extra), if installed;
  a missing pymeshlab is reported in the row, not faked.
Each case runs in a fresh process (its own peak RSS) and leaves its mesh in a scratch folder;
the parent then measures each against the input: symmetric mean and Hausdorff surface distance
(pipeline/mesh_distance.py, sampled), watertightness, and ACMR (FIFO 32) as it came out and
after the simplify stage's vertex-cache ordering (pipeline/vertex_cache.py).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from importlib.metadata import version
from pathlib import Path

import numpy as np
import trimesh

from pipeline.analytic_sdf import BumpySphere
from pipeline.block_grid import BlockGrid
from pipeline.mesh_distance import surface_distance
from pipeline.vertex_cache import acmr, optimise_order
from workers.benchmark_process import machine, peak_rss_bytes, run_case, start_ray_workers

FIELD = BumpySphere()
EXTENT = 1.3
IMPLS = ("kiln", "fast_simplification", "pymeshlab")
PEERS = ("fast_simplification", "pymeshlab")
SAMPLES = 200_000


def benchmark_simplify(resolution: int = 800, ratio: float = 0.1) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks")."""
    with tempfile.TemporaryDirectory(prefix="kiln-bench-simplify-") as tmp:
        source = Path(tmp) / "input.npz"
        made = run_case(__name__, ["mesh", str(resolution), str(source)], timeout_s=3600)
        vertices, faces = _load(source)
        ordered = optimise_order(vertices, faces)[1]
        made |= {"acmr_32": acmr(faces, 32), "acmr_32_ordered": acmr(ordered, 32)}
        rows = []
        for impl in IMPLS:
            out = Path(tmp) / f"{impl}.npz"
            row = run_case(__name__, [impl, str(source), str(ratio), str(out)], timeout_s=3600)
            if out.exists():
                row |= _quality(vertices, faces, *_load(out))
            rows.append(row)
    return {
        "bench": "simplify",
        "machine": machine(),
        "config": {
            "mesh": repr(FIELD),
            "resolution": resolution,
            "faces_in": made["faces"],
            "vertices_in": made["vertices"],
            "watertight_in": made["watertight"],
            "acmr_32_in": made["acmr_32"],
            "acmr_32_in_ordered": made["acmr_32_ordered"],
            "ratio": ratio,
            "ray_workers": 2,
            "distance_samples": SAMPLES,
        },
        "rows": rows,
        "ratios": _ratios(rows),
    }


def _ratios(rows: list[dict]) -> dict:
    by_impl = {r["impl"]: r for r in rows if "seconds" in r}
    ratios = {}
    for peer in PEERS:
        if "kiln" in by_impl and peer in by_impl:
            for figure in ("seconds", "mean_distance", "hausdorff_distance", "peak_rss_bytes"):
                ratios[f"{figure}.decimate.kiln_over_{peer}"] = (
                    by_impl["kiln"][figure] / by_impl[peer][figure]
                )
    return ratios


def _quality(vertices, faces, out_vertices, out_faces) -> dict:
    distance = surface_distance(vertices, faces, out_vertices, out_faces, samples=SAMPLES)
    _, ordered, _ = optimise_order(out_vertices, out_faces)
    return {
        "mean_distance": distance["mean"],
        "hausdorff_distance": distance["hausdorff"],
        "watertight": bool(trimesh.Trimesh(out_vertices, out_faces, process=False).is_watertight),
        "acmr_32": acmr(out_faces, 32),
        "acmr_32_ordered": acmr(ordered, 32),
        "acmr_16_ordered": acmr(ordered, 16),
    }


def _load(path: Path) -> tuple[np.ndarray, np.ndarray]:
    with np.load(path) as data:
        return data["vertices"], data["faces"]


def _save(path: Path, vertices: np.ndarray, faces: np.ndarray) -> None:
    np.savez(path, vertices=np.asarray(vertices, np.float32), faces=np.asarray(faces, np.int32))


def _row(impl: str, seconds: float, faces: np.ndarray, **extra) -> dict:
    return {
        "case": "decimate",
        "impl": impl,
        "seconds": seconds,
        "peak_rss_bytes": peak_rss_bytes(),
        "faces": int(len(faces)),
    } | extra


# --- cases, each in a fresh process ---------------------------------------------------------


def _mesh_case(resolution: int, path: Path) -> dict:
    import ray

    from workers.block_meshing import mesh_field

    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    grid = BlockGrid(resolution, 64, -EXTENT, EXTENT)
    vertices, faces, _ = mesh_field(FIELD, grid, lipschitz=2.0)
    ray.shutdown()
    vertices = grid.coords(vertices).astype(np.float32)
    _save(path, vertices, faces)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    return {"vertices": len(vertices), "faces": len(faces), "watertight": mesh.is_watertight}


def _kiln_case(source: Path, ratio: float, out: Path) -> dict:
    import ray

    from workers.sharded_simplification import simplify_on_ray

    vertices, faces = _load(source)
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    start_ray_workers(2, "workers.sharded_simplification")
    start = time.perf_counter()
    mesh, figures = simplify_on_ray(vertices, faces, round(len(faces) * ratio))
    seconds = time.perf_counter() - start
    ray.shutdown()
    _save(out, mesh.vertices, mesh.faces)
    workers_peak = sum(figures.peak_rss.values())
    return _row("kiln", seconds, mesh.faces, chunks=figures.tasks) | {
        "peak_rss_bytes": peak_rss_bytes() + workers_peak
    }


def _fast_simplification_case(source: Path, ratio: float, out: Path) -> dict:
    from pipeline.quadric_simplification import simplify

    vertices, faces = _load(source)
    start = time.perf_counter()
    mesh = simplify(vertices, faces, round(len(faces) * ratio))
    seconds = time.perf_counter() - start
    _save(out, mesh.vertices, mesh.faces)
    return _row("fast_simplification", seconds, mesh.faces)


def _pymeshlab_case(source: Path, ratio: float, out: Path) -> dict:
    try:
        import pymeshlab
    except ImportError:
        return {"case": "decimate", "impl": "pymeshlab", "missing": "pip install -e '.[bench]'"}
    vertices, faces = _load(source)
    start = time.perf_counter()
    meshes = pymeshlab.MeshSet()
    meshes.add_mesh(pymeshlab.Mesh(vertices.astype(np.float64), faces))
    meshes.meshing_decimation_quadric_edge_collapse(targetfacenum=round(len(faces) * ratio))
    result = meshes.current_mesh()
    seconds = time.perf_counter() - start
    _save(out, result.vertex_matrix(), result.face_matrix())
    return _row("pymeshlab", seconds, result.face_matrix(), version=version("pymeshlab"))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one case of kiln bench simplify (prints JSON)")
    parser.add_argument("case", choices=("mesh", *IMPLS))
    parser.add_argument("args", nargs="+")
    args = parser.parse_args(argv)
    if args.case == "mesh":
        result = _mesh_case(int(args.args[0]), Path(args.args[1]))
    else:
        source, ratio, out = Path(args.args[0]), float(args.args[1]), Path(args.args[2])
        case = {
            "kiln": _kiln_case,
            "fast_simplification": _fast_simplification_case,
            "pymeshlab": _pymeshlab_case,
        }[args.case]
        result = case(source, ratio, out)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

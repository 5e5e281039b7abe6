"""`kiln bench fusion`: the same depth maps fused into the same grid by Kiln and by Open3D.

The scene is a triangle mesh inside the unit ball (where the contraction is the identity, so
Kiln's contracted grid and Open3D's world grid are the same grid): a sphere, a box and a ground
slab, plus thin structures two voxels across (a plate and a rod), which fusion must keep.
`views` cameras orbit it looking at the origin; Embree renders each one's z-depth (misses are
+inf for Kiln, 0 -- "no depth" -- for Open3D, which takes no infinities).

The grid: `resolution` points per axis over [-1, 1]^3 (voxel 2 / (resolution - 1)), truncation
3 voxels. With an even resolution the grid points sit at (n + 1/2) voxels, which is where
Open3D's `ScalableTSDFVolume` puts its voxel centres, so both sample the same points. Every case
runs in a fresh Python process, so its peak RSS is its own; `working_set_bytes` is peak RSS
minus the RSS just before the work (interpreter, imports and the loaded depth maps):
- `kiln`: pipeline/volumetric_fusion.py (numpy, block-sparse, free-space carving) and
  pipeline/block_marching_cubes.py.
- `open3d`: `open3d.pipelines.integration.ScalableTSDFVolume` (the legacy TSDF; its integrate
  works in 0.19; 0.20's was seen to integrate nothing), then `extract_triangle_mesh`.
- `open3d_vbg`: `open3d.t.geometry.VoxelBlockGrid` on the CPU, the tensor API, extracting
  every observed voxel (weight >= 0.5, not its default of 3 views) as the others do.
The Open3D cases run with `PEER_ENV` (OpenMP threads wait passively). Each case runs `repeats`
times, the cases taking turns, and keeps its fastest run.
`seconds` is integration plus extraction. `chamfer_voxels.<case>.kiln_vs_<peer>` is the
symmetric mean distance between points sampled on the two meshes, in voxels;
`accuracy_voxels` (mean distance from the mesh to the scene) and `thin_recall` (the fraction
of points on the thin structures within one voxel of the mesh) compare each mesh with the
scene. Peers that are not installed (`pip install .[bench]`) are listed under `missing` and
left out.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import trimesh
from scipy.spatial import cKDTree

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera, look_at
from pipeline.rasteriser import depth_maps
from workers.benchmark_process import machine, peak_rss_bytes, rss_bytes, run_case

PEERS = ("open3d", "open3d_vbg")
TRUNCATION_VOXELS = 3.0
BLOCK_CELLS = 8
ORBIT_RADIUS = 1.8
FOV_X_DEG = 60.0
SAMPLES = 200_000  # points sampled on each mesh for the Chamfer distance
# OpenMP threads that spin while they wait collapse when another process holds a core (seen
# here: Open3D's integration 52-65 s instead of 4 s); waiting passively measures the algorithm.
PEER_ENV = {"OMP_WAIT_POLICY": "PASSIVE"}


def benchmark_grid(resolution: int) -> BlockGrid:
    return BlockGrid(resolution, BLOCK_CELLS, -1.0, 1.0)


def benchmark_scene(voxel: float) -> tuple[trimesh.Trimesh, trimesh.Trimesh]:
    """The whole scene and its thin structures alone (a plate 2 voxels thick, a rod 2 voxels
    across), inside the unit ball."""
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=0.25)
    sphere.apply_translation([-0.3, 0.15, -0.05])
    box = trimesh.creation.box([0.3, 0.3, 0.3])
    box.apply_translation([0.25, -0.2, -0.17])
    ground = trimesh.creation.box([1.1, 1.1, 0.05])
    ground.apply_translation([0.0, 0.0, -0.345])
    plate = trimesh.creation.box([0.45, 2 * voxel, 0.35])
    plate.apply_transform(trimesh.transformations.rotation_matrix(0.4, [0, 0, 1]))
    plate.apply_translation([0.2, 0.3, 0.0])
    rod = trimesh.creation.cylinder(radius=voxel, height=0.6, sections=24)
    rod.apply_transform(trimesh.transformations.rotation_matrix(0.2, [1, 0, 0]))
    rod.apply_translation([-0.05, -0.3, 0.0])
    thin = trimesh.util.concatenate([plate, rod])
    return trimesh.util.concatenate([sphere, box, ground, thin]), thin


def orbit_cameras(views: int, width: int, height: int) -> list[Camera]:
    """Cameras on two turns around the origin, the elevation swinging between 10 and 55 deg."""
    focal = 0.5 * width / np.tan(0.5 * np.radians(FOV_X_DEG))
    cameras = []
    for k in range(views):
        azimuth = 4.0 * np.pi * k / views
        elevation = np.radians(32.5 + 22.5 * np.sin(6.0 * np.pi * k / views))
        eye = ORBIT_RADIUS * np.array(
            [
                np.cos(elevation) * np.cos(azimuth),
                np.cos(elevation) * np.sin(azimuth),
                np.sin(elevation),
            ]
        )
        c2w = look_at(eye, np.zeros(3))
        cameras.append(Camera(focal, focal, width / 2, height / 2, width, height, c2w))
    return cameras


def benchmark_fusion(
    views: int = 50,
    width: int = 640,
    height: int = 480,
    resolution: int = 512,
    peers: tuple[str, ...] = PEERS,
    repeats: int = 3,
    samples: int = SAMPLES,
    timeout_s: float = 1800,
) -> dict:
    """The benchmark's JSON object (design.md, "Benchmarks"). Each case runs `repeats` times,
    the cases taking turns; a row keeps its fastest run (`seconds_runs` lists them all), so a
    burst of load from elsewhere on the machine does not decide a ratio."""
    grid = benchmark_grid(resolution)
    scene, thin = benchmark_scene(grid.voxel)
    cameras = orbit_cameras(views, width, height)
    case = str(resolution)
    rows, meshes, missing = [], {}, {}
    with tempfile.TemporaryDirectory(prefix="kiln-bench-fusion-") as tmp:
        folder = Path(tmp)
        np.savez(
            folder / "input.npz",
            depths=depth_maps(scene.vertices, scene.faces, cameras),
            c2w=np.stack([c.c2w for c in cameras]),
            intrinsics=np.array([cameras[0].fx, cameras[0].fy, cameras[0].cx, cameras[0].cy]),
            resolution=resolution,
        )
        runs: dict[str, list[dict]] = {}
        for _ in range(repeats):
            for impl in ("kiln", *peers):
                if impl in missing:
                    continue
                report = _run_case(impl, folder, timeout_s)
                if "missing" in report:
                    missing[impl] = report["missing"]
                else:
                    runs.setdefault(impl, []).append(report)
        for impl, reports in runs.items():
            best = min(reports, key=lambda r: r["seconds"])
            seconds = [round(r["seconds"], 3) for r in reports]
            rows.append({"case": case, "impl": impl, **best, "seconds_runs": seconds})
            with np.load(folder / f"{impl}.npz") as mesh:
                meshes[impl] = trimesh.Trimesh(mesh["vertices"], mesh["faces"], process=False)
    for row in rows:
        mesh = meshes[row["impl"]]
        row["accuracy_voxels"] = accuracy(mesh, scene, samples) / grid.voxel
        row["thin_recall"] = recall(mesh, thin, grid.voxel, samples)
    return {
        "bench": "fusion",
        "machine": machine(),
        "config": {
            "views": views,
            "image": [width, height],
            "resolution": resolution,
            "bounds": [grid.lo, grid.hi],
            "voxel": grid.voxel,
            "truncation_voxels": TRUNCATION_VOXELS,
            "block_cells": BLOCK_CELLS,
            "scene": "sphere, box, ground slab; plate and rod 2 voxels thick",
            "kiln": "linear weights behind the surface, carving at free >= 2 and >= half the votes",
            "depth": "z-depth, Embree; misses +inf (kiln) / 0 (open3d)",
            "chamfer_samples": samples,
            "repeats": repeats,
            "peer_env": PEER_ENV,
        },
        "rows": rows,
        "ratios": _ratios(rows, meshes, case, grid.voxel, samples),
        "missing": missing,
    }


def chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, samples: int = SAMPLES) -> float:
    """Symmetric mean distance between points sampled on two meshes (their units)."""
    if len(a.faces) == 0 or len(b.faces) == 0:
        return float("inf")
    pa = trimesh.sample.sample_surface(a, samples, seed=0)[0]
    pb = trimesh.sample.sample_surface(b, samples, seed=1)[0]
    return 0.5 * float(cKDTree(pb).query(pa)[0].mean() + cKDTree(pa).query(pb)[0].mean())


def accuracy(mesh: trimesh.Trimesh, truth: trimesh.Trimesh, samples: int = SAMPLES) -> float:
    """Mean distance from points sampled on `mesh` to `truth` (the parts no camera saw, such
    as the ground's underside, do not count against it as they would in a Chamfer distance)."""
    if len(mesh.faces) == 0:
        return float("inf")
    points = trimesh.sample.sample_surface(mesh, samples, seed=0)[0]
    truth_points = trimesh.sample.sample_surface(truth, 4 * samples, seed=1)[0]
    return float(cKDTree(truth_points).query(points)[0].mean())


def recall(
    mesh: trimesh.Trimesh, truth: trimesh.Trimesh, tolerance: float, samples: int = SAMPLES
) -> float:
    """The fraction of points sampled on `truth` within `tolerance` of `mesh`."""
    if len(mesh.faces) == 0:
        return 0.0
    points = trimesh.sample.sample_surface(mesh, samples, seed=0)[0]
    truth_points = trimesh.sample.sample_surface(truth, samples // 4, seed=1)[0]
    return float(np.mean(cKDTree(points).query(truth_points)[0] < tolerance))


def _ratios(rows: list[dict], meshes: dict, case: str, voxel: float, samples: int) -> dict:
    kiln = next(r for r in rows if r["impl"] == "kiln")
    ratios = {}
    for peer in (r for r in rows if r["impl"] != "kiln"):
        name = peer["impl"]
        for figure in (
            "seconds",
            "integrate_seconds",
            "extract_seconds",
            "peak_rss_bytes",
            "working_set_bytes",
        ):
            ratios[f"{figure}.{case}.kiln_over_{name}"] = kiln[figure] / peer[figure]
        ratios[f"chamfer_voxels.{case}.kiln_vs_{name}"] = (
            chamfer(meshes["kiln"], meshes[name], samples) / voxel
        )
    return ratios


def _run_case(impl: str, folder: Path, timeout_s: float) -> dict:
    env = {**os.environ, **PEER_ENV} if impl != "kiln" else None
    return run_case("workers.fusion_benchmark", [impl, str(folder)], timeout_s, env)


# -- the cases, each in its own process ---------------------------------------------------------


def _load(folder: Path) -> tuple[np.ndarray, list[Camera], BlockGrid]:
    with np.load(folder / "input.npz") as data:
        depths, c2w, (fx, fy, cx, cy) = data["depths"], data["c2w"], data["intrinsics"]
        grid = benchmark_grid(int(data["resolution"]))
    h, w = depths.shape[1:]
    return depths, [Camera(fx, fy, cx, cy, w, h, pose) for pose in c2w], grid


def _kiln_case(folder: Path) -> dict:
    from pipeline.volumetric_fusion import FusionParams, carved, extract_mesh, fuse_depth_maps

    depths, cameras, grid = _load(folder)
    params = FusionParams(truncation_voxels=TRUNCATION_VOXELS)
    passes = []  # when each of the three passes over the views ended

    def progress(done: int, total: int) -> None:
        if done % len(cameras) == 0:
            passes.append(time.perf_counter())

    baseline = rss_bytes()
    start = time.perf_counter()
    volume = fuse_depth_maps(depths, cameras, grid, params, progress)
    middle = time.perf_counter()
    vertices, faces = extract_mesh(volume, params)
    end = time.perf_counter()
    allocate, band, free = np.diff([start, *passes])
    figures = {
        "allocate_seconds": allocate,
        "band_seconds": band,
        "free_seconds": free,
        "blocks": len(volume.blocks),
        "voxels": int(volume.weight.size),
        "carved": int(carved(volume, params).sum()),
    }
    return _report(folder, "kiln", middle - start, end - middle, baseline, vertices, faces) | (
        figures
    )


def _open3d_case(folder: Path) -> dict:
    import open3d as o3d

    depths, cameras, grid = _load(folder)
    cam = cameras[0]
    # Open3D puts pixel centres at integer coordinates, Kiln at +0.5.
    intrinsic = o3d.camera.PinholeCameraIntrinsic(
        cam.width, cam.height, cam.fx, cam.fy, cam.cx - 0.5, cam.cy - 0.5
    )
    colour = o3d.geometry.Image(np.zeros((cam.height, cam.width, 3), np.uint8))
    volume = o3d.pipelines.integration.ScalableTSDFVolume(
        voxel_length=grid.voxel,
        sdf_trunc=TRUNCATION_VOXELS * grid.voxel,
        color_type=o3d.pipelines.integration.TSDFVolumeColorType.NoColor,
    )
    baseline = rss_bytes()
    start = time.perf_counter()
    for depth, camera in zip(depths, cameras, strict=True):
        image = o3d.geometry.Image(np.where(np.isfinite(depth), depth, 0).astype(np.float32))
        rgbd = o3d.geometry.RGBDImage.create_from_color_and_depth(
            colour, image, depth_scale=1.0, depth_trunc=1e6, convert_rgb_to_intensity=False
        )
        volume.integrate(rgbd, intrinsic, np.vstack([camera.w2c, [0, 0, 0, 1]]))
    middle = time.perf_counter()
    mesh = volume.extract_triangle_mesh()
    end = time.perf_counter()
    vertices, faces = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    report = _report(folder, "open3d", middle - start, end - middle, baseline, vertices, faces)
    return report | {"api": "open3d.pipelines.integration.ScalableTSDFVolume"} | _version(o3d)


def _open3d_vbg_case(folder: Path) -> dict:
    import open3d as o3d
    import open3d.core as o3c

    depths, cameras, grid = _load(folder)
    cam = cameras[0]
    # VoxelBlockGrid voxels sit at integer multiples of the voxel size; Kiln's at n + 1/2.
    # Shifting the world by half a voxel puts them on the same points.
    shift = np.eye(4)
    shift[:3, 3] = -0.5 * grid.voxel
    intrinsic = o3c.Tensor(
        np.array([[cam.fx, 0, cam.cx - 0.5], [0, cam.fy, cam.cy - 0.5], [0, 0, 1.0]])
    )
    vbg = o3d.t.geometry.VoxelBlockGrid(
        attr_names=("tsdf", "weight"),
        attr_dtypes=(o3c.float32, o3c.float32),
        attr_channels=((1), (1)),
        voxel_size=grid.voxel,
        block_resolution=16,
        block_count=20_000,  # the hash map's initial capacity; it grows when full
        device=o3c.Device("CPU:0"),
    )
    baseline = rss_bytes()
    start = time.perf_counter()
    for depth, camera in zip(depths, cameras, strict=True):
        extrinsic = o3c.Tensor(np.vstack([camera.w2c, [0, 0, 0, 1]]) @ shift)
        image = o3d.t.geometry.Image(
            o3c.Tensor(np.where(np.isfinite(depth), depth, 0).astype(np.float32))
        )
        blocks = vbg.compute_unique_block_coordinates(
            image, intrinsic, extrinsic, 1.0, 1e6, TRUNCATION_VOXELS
        )
        vbg.integrate(blocks, image, intrinsic, extrinsic, 1.0, 1e6, TRUNCATION_VOXELS)
    middle = time.perf_counter()
    mesh = vbg.extract_triangle_mesh(weight_threshold=0.5)  # observed (default 3 views)
    end = time.perf_counter()
    vertices = mesh.vertex.positions.numpy().astype(np.float64) + 0.5 * grid.voxel
    faces = mesh.triangle.indices.numpy()
    report = _report(folder, "open3d_vbg", middle - start, end - middle, baseline, vertices, faces)
    return report | {"api": "open3d.t.geometry.VoxelBlockGrid"} | _version(o3d)


def _version(o3d) -> dict:
    return {"version": o3d.__version__}


def _report(folder, impl, integrate_s, extract_s, baseline, vertices, faces) -> dict:
    peak = peak_rss_bytes()
    np.savez(folder / f"{impl}.npz", vertices=vertices, faces=faces)
    views = len(np.load(folder / "input.npz")["c2w"])
    return {
        "seconds": integrate_s + extract_s,
        "integrate_seconds": integrate_s,
        "extract_seconds": extract_s,
        "ms_per_frame": 1000 * integrate_s / views,
        "peak_rss_bytes": int(peak),
        "working_set_bytes": int(peak - baseline),
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
    }


CASES = {"kiln": _kiln_case, "open3d": _open3d_case, "open3d_vbg": _open3d_vbg_case}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="one case of kiln bench fusion (prints JSON)")
    parser.add_argument("impl", choices=tuple(CASES))
    parser.add_argument("folder", type=Path)
    args = parser.parse_args(argv)
    try:
        report = CASES[args.impl](args.folder)
    except ImportError as error:  # a peer that is not installed
        report = {"missing": f"{error} (pip install .[bench])"}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())

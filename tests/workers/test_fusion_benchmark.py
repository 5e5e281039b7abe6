import importlib
import math

import numpy as np

from pipeline.rasteriser import depth_maps
from workers.fusion_benchmark import (
    PEERS,
    benchmark_fusion,
    benchmark_grid,
    benchmark_scene,
    orbit_cameras,
)


def importable(name: str) -> bool:
    try:
        importlib.import_module(name)
    except ImportError:
        return False
    return True


def test_a_small_fusion_benchmark_has_the_design_shape_and_agrees_with_the_scene():
    result = benchmark_fusion(
        views=6, width=96, height=72, resolution=64, repeats=1, samples=20_000
    )
    assert set(result) >= {"bench", "machine", "config", "rows", "ratios", "missing"}
    assert result["bench"] == "fusion" and result["config"]["resolution"] == 64
    installed = set(PEERS) if importable("open3d") else set()
    assert {r["impl"] for r in result["rows"]} == {"kiln"} | installed
    assert set(result["missing"]) == set(PEERS) - installed
    for row in result["rows"]:
        assert row["case"] == "64" and row["faces"] > 0
        assert row["seconds"] > 0 and row["peak_rss_bytes"] > row["working_set_bytes"] > 0
        assert math.isfinite(row["accuracy_voxels"]) and 0 <= row["thin_recall"] <= 1
    kiln = next(r for r in result["rows"] if r["impl"] == "kiln")
    assert kiln["accuracy_voxels"] < 0.5 and kiln["thin_recall"] > 0.8
    for peer in installed:
        assert result["ratios"][f"chamfer_voxels.64.kiln_vs_{peer}"] < 1.0
        assert result["ratios"][f"seconds.64.kiln_over_{peer}"] > 0


def test_the_scene_is_inside_the_unit_ball_and_seen_by_every_camera():
    grid = benchmark_grid(512)
    scene, thin = benchmark_scene(grid.voxel)
    assert np.linalg.norm(scene.vertices, axis=1).max() < 0.9
    assert np.ptp(thin.vertices @ thin.face_normals[0]) > 0  # not degenerate
    cameras = orbit_cameras(4, 64, 48)
    depths = depth_maps(scene.vertices, scene.faces, cameras)
    assert depths.shape == (4, 48, 64) and depths.dtype == np.float32
    hit = np.isfinite(depths)
    assert hit.mean(axis=(1, 2)).min() > 0.2 and np.all(depths[hit] > 1.0)

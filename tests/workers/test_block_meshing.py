import numpy as np
import pytest
import ray
import trimesh
from skimage.measure import marching_cubes

from pipeline.analytic_sdf import Torus
from pipeline.block_grid import BlockGrid
from workers.block_meshing import mesh_field
from workers.mesh_benchmark import benchmark_mesh

TORUS = Torus((0.0123, -0.0311, 0.0217), 1.1, 0.5)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_ray_tasks_give_the_dense_marching_cubes_mesh():
    grid = BlockGrid(resolution=97, block_cells=16)
    calls = []
    vertices, faces, stats = mesh_field(
        TORUS, grid, blocks_per_task=3, progress=lambda d, t: calls.append((d, t))
    )
    index = np.stack(np.meshgrid(*[np.arange(97)] * 3, indexing="ij"), -1)
    dense = TORUS(grid.coords(index).reshape(-1, 3)).reshape((97,) * 3)
    dense_v, dense_f, _, _ = marching_cubes(dense, 0.0)

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.euler_number == 0
    assert len(vertices) == len(dense_v) and len(faces) == len(dense_f)
    assert 0 < stats.blocks_active < stats.blocks_total == 216
    assert stats.points_evaluated < dense.size / 2
    assert stats.tasks == -(-stats.blocks_active // 3)
    assert calls[-1] == (stats.tasks, stats.tasks)


def test_a_field_with_no_surface_gives_an_empty_mesh():
    vertices, faces, stats = mesh_field(Torus((5.0, 5.0, 5.0), 0.5, 0.1), BlockGrid(33, 8))
    assert vertices.shape == (0, 3) and faces.shape == (0, 3) and stats.tasks == 0


def test_the_benchmark_reports_both_implementations_and_their_ratios():
    result = benchmark_mesh(resolutions=(64,), dense_max=64)
    assert result["bench"] == "mesh"
    rows = {r["impl"]: r for r in result["rows"]}
    assert set(rows) == {"kiln", "skimage"}
    assert rows["kiln"]["vertices"] == rows["skimage"]["vertices"] > 0
    for figure in ("seconds", "peak_rss_bytes", "working_set_bytes"):
        assert result["ratios"][f"{figure}.64.kiln_over_skimage"] > 0

import numpy as np
import pytest
import ray
import trimesh

from pipeline.analytic_sdf import BumpySphere
from pipeline.block_grid import BlockGrid
from pipeline.quadric_simplification import simplify
from workers.block_meshing import mesh_field
from workers.sharded_simplification import chunk_count, simplify_on_ray


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def bumpy():
    grid = BlockGrid(161, 32, -1.3, 1.3)
    vertices, faces, _ = mesh_field(BumpySphere(), grid, lipschitz=2.0)
    return grid.coords(vertices).astype(np.float32), faces


def test_chunk_count():
    assert chunk_count(1_000, 2_000, 2) == 1
    assert chunk_count(2_001, 2_000, 2) == 2
    assert chunk_count(5_000, 2_000, 2) == 4  # 3 needed, rounded up to the 2 workers
    assert chunk_count(5_000, 2_000, 4) == 4


def test_sharded_matches_one_call_in_size_and_stays_watertight(bumpy):
    vertices, faces = bumpy
    assert trimesh.Trimesh(vertices, faces, process=False).is_watertight
    target = len(faces) // 8
    sharded, figures = simplify_on_ray(vertices, faces, target, chunk_faces=len(faces) // 3)
    single = simplify(vertices, faces, target)
    assert figures.tasks == 4  # 3 chunks needed, 4 for 2 workers
    assert trimesh.Trimesh(sharded.vertices, sharded.faces, process=False).is_watertight
    assert abs(len(sharded.faces) - len(single.faces)) < 0.1 * target
    # Within the input's bounds and near its surface (the radius of the relief is 1 +- 0.05).
    radius = np.linalg.norm(sharded.vertices, axis=1)
    assert np.all(np.abs(radius - 1.0) < 0.08)


def test_sharded_is_the_same_every_run(bumpy):
    vertices, faces = bumpy
    a, _ = simplify_on_ray(vertices, faces, len(faces) // 4, chunks=3)
    b, _ = simplify_on_ray(vertices, faces, len(faces) // 4, chunks=3)
    assert np.array_equal(a.vertices, b.vertices) and np.array_equal(a.faces, b.faces)


def test_a_small_mesh_takes_one_call(bumpy):
    vertices, faces = bumpy
    mesh, figures = simplify_on_ray(vertices, faces, len(faces) // 4)
    assert figures.tasks == 1
    assert np.array_equal(mesh.faces, simplify(vertices, faces, len(faces) // 4).faces)

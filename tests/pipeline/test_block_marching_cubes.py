import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from skimage.measure import marching_cubes

from pipeline.analytic_sdf import Sphere, Torus
from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import march_block, weld_blocks

SOLIDS = {
    "sphere": (Sphere((0.0123, -0.031, 0.0457), 1.1071), 2),
    "torus": (Torus((0.0123, -0.031, 0.0457), 1.0, 0.4071), 0),
}


def dense_values(fn, grid: BlockGrid) -> np.ndarray:
    index = np.stack(np.meshgrid(*[np.arange(grid.resolution)] * 3, indexing="ij"), -1)
    return fn(grid.coords(index).reshape(-1, 3)).reshape((grid.resolution,) * 3)


def blockwise(values: np.ndarray, grid: BlockGrid, valid=None):
    meshes = []
    for block in grid.all_blocks():
        o = grid.block_origin(block)
        n = grid.block_shape(block)
        s = tuple(slice(a, a + b) for a, b in zip(o, n, strict=True))
        meshes.append(march_block(values[s], tuple(o), 0.0, None if valid is None else valid[s]))
    return weld_blocks(meshes)


def hausdorff(a: np.ndarray, b: np.ndarray) -> float:
    return max(cKDTree(b).query(a)[0].max(), cKDTree(a).query(b)[0].max())


@pytest.mark.parametrize("name", SOLIDS)
def test_blocks_weld_into_the_dense_mesh(name):
    fn, euler = SOLIDS[name]
    grid = BlockGrid(resolution=65, block_cells=8)  # 8 x 8 x 8 blocks
    values = dense_values(fn, grid)
    vertices, faces = blockwise(values, grid)
    dense_v, dense_f, _, _ = marching_cubes(values, 0.0)

    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight
    assert mesh.euler_number == euler
    assert mesh.volume > 0  # normals point out of the solid
    assert len(vertices) == len(dense_v) and len(faces) == len(dense_f)
    assert hausdorff(vertices, dense_v) < 1e-6 * (grid.resolution - 1)


def test_blocks_of_uneven_size_at_the_far_end_weld_too():
    fn, _ = SOLIDS["torus"]
    grid = BlockGrid(resolution=50, block_cells=16)  # 49 cells: blocks of 16, 16, 16, 1
    values = dense_values(fn, grid)
    vertices, faces = blockwise(values, grid)
    assert trimesh.Trimesh(vertices, faces, process=False).is_watertight
    assert len(vertices) == len(marching_cubes(values, 0.0)[0])


def test_invalid_points_remove_exactly_the_cells_that_touch_them():
    fn, _ = SOLIDS["sphere"]
    grid = BlockGrid(resolution=33, block_cells=8)
    values = dense_values(fn, grid)
    valid = np.ones(values.shape, bool)
    valid[:, :, 20:] = False
    vertices, faces = blockwise(values, grid, valid)
    # Cells with a corner at z >= 20 are gone: cell 19 (z from 19 to 20) too.
    assert vertices[faces].reshape(-1, 3)[:, 2].max() <= 19.0
    full_v, full_f = blockwise(values, grid)
    kept = full_v[full_f].mean(axis=1)[:, 2] < 19.0  # faces of cells 0..18
    assert len(faces) == kept.sum()


def test_an_iso_value_at_a_grid_point_still_gives_a_closed_mesh():
    grid = BlockGrid(resolution=33, block_cells=8)
    fn = Sphere((0.0, 0.0, 0.0), 1.0)  # radius 1 puts grid points exactly on the surface
    vertices, faces = blockwise(dense_values(fn, grid), grid)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.euler_number == 2


def test_a_block_without_a_crossing_is_empty():
    mesh = march_block(np.ones((9, 9, 9), np.float32), (0, 0, 0), 0.0)
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)

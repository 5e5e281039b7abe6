import numpy as np
import pytest

from pipeline.analytic_sdf import Sphere, Torus
from pipeline.block_grid import BlockGrid, evaluate_block, surface_blocks
from pipeline.block_marching_cubes import march_block, weld_blocks


def dense_values(fn, grid: BlockGrid) -> np.ndarray:
    index = np.stack(np.meshgrid(*[np.arange(grid.resolution)] * 3, indexing="ij"), -1)
    return fn(grid.coords(index).reshape(-1, 3)).reshape((grid.resolution,) * 3)


def block_slices(grid, block):
    return tuple(
        slice(o, o + n)
        for o, n in zip(grid.block_origin(block), grid.block_shape(block), strict=True)
    )


def test_blocks_tile_the_grid_sharing_one_layer_of_points():
    grid = BlockGrid(resolution=50, block_cells=16)
    count = np.zeros((50, 50, 50), int)
    for block in grid.all_blocks():
        count[block_slices(grid, block)] += 1
    assert count.min() >= 1
    assert count[0, 0, 0] == 1 and count[16, 0, 0] == 2 and count[16, 16, 16] == 8


def test_block_points_are_the_grid_coordinates():
    grid = BlockGrid(resolution=33, block_cells=8)
    points = grid.block_points((1, 2, 3))
    assert points.shape == (9, 9, 9, 3)
    np.testing.assert_allclose(points[0, 0, 0], -2.0 + np.array([8, 16, 24]) * 4.0 / 32)


@pytest.mark.parametrize("fn", [Sphere((0.1, 0.0, -0.05), 1.03), Torus((0, 0, 0), 1.0, 0.33)])
def test_surface_blocks_hold_every_block_with_a_crossing(fn):
    grid = BlockGrid(resolution=65, block_cells=8)
    values = dense_values(fn, grid)
    kept = {tuple(b) for b in surface_blocks(fn, grid)}
    for block in grid.all_blocks():
        v = values[block_slices(grid, block)]
        if v.min() < 0 < v.max():
            assert tuple(block) in kept
    assert len(kept) < grid.num_blocks / 2


def test_sub_block_skipping_keeps_every_sign_and_the_exact_values_it_evaluates():
    fn = Torus((0.02, -0.01, 0.0), 1.1, 0.31)
    grid = BlockGrid(resolution=129, block_cells=32)
    values = dense_values(fn, grid)
    evaluated_total = 0
    meshes, dense_meshes = [], []
    for block in surface_blocks(fn, grid):
        result = evaluate_block(fn, grid, block, sub_cells=8)
        exact = values[block_slices(grid, block)]
        assert np.array_equal(np.sign(result.values), np.sign(exact))
        assert np.array_equal(result.values[result.evaluated], exact[result.evaluated])
        evaluated_total += result.evaluated.sum()
        origin = tuple(grid.block_origin(block))
        meshes.append(march_block(result.values, origin, 0.0))
        dense_meshes.append(march_block(exact, origin, 0.0))
    v, f = weld_blocks(meshes)
    dv, df = weld_blocks(dense_meshes)
    assert np.array_equal(v, dv) and np.array_equal(f, df)
    assert evaluated_total < 0.5 * values.size  # only the band around the surface

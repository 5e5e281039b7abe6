import numpy as np
import trimesh

from pipeline.analytic_sdf import Sphere, Torus
from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import march_block, weld_blocks
from pipeline.region_growing import cells_to_masks, dilate, grow_regions, vertex_cells


def dense_values(fn, grid: BlockGrid) -> np.ndarray:
    index = np.stack(np.meshgrid(*[np.arange(grid.resolution)] * 3, indexing="ij"), -1)
    return fn(grid.coords(index).reshape(-1, 3)).reshape((grid.resolution,) * 3)


def dense_mesher(values, grid):
    def mesher(masks):
        out = {}
        for block, mask in masks.items():
            o, n = grid.block_origin(block), grid.block_shape(block)
            s = tuple(slice(a, a + b) for a, b in zip(o, n, strict=True))
            out[block] = march_block(values[s], tuple(o), 0.0, cells=mask)
        return out

    return mesher


def masks_to_cells(masks, grid):
    parts = [np.argwhere(m) + np.asarray(b) * grid.block_cells for b, m in masks.items()]
    return {tuple(c) for c in np.concatenate(parts)}


def test_dilate_matches_a_brute_force_box_dilation():
    grid = BlockGrid(resolution=41, block_cells=8)  # 40 cells per axis
    rng = np.random.default_rng(0)
    cells = rng.integers(0, 40, size=(30, 3))
    got = masks_to_cells(dilate(cells_to_masks(cells, grid), grid, reach=3), grid)
    want = set()
    for c in cells:
        for d in np.ndindex(7, 7, 7):
            q = c + np.asarray(d) - 3
            if q.min() >= 0 and q.max() < 40:
                want.add(tuple(q))
    assert got == want


def test_growing_closes_a_hole_in_the_visibility_mask_and_nothing_else_changes():
    fn = Sphere((0.021, -0.013, 0.034), 1.213)
    grid = BlockGrid(resolution=65, block_cells=16)
    values = dense_values(fn, grid)
    mesher = dense_mesher(values, grid)
    full = mesher(
        {
            tuple(b): np.ones(tuple(n - 1 for n in grid.block_shape(b)), bool)
            for b in grid.all_blocks()
        }
    )
    full_v, full_f = weld_blocks(full.values())

    # "Seen" cells: the surface's cells, except a cap of radius ~12 cells around +z.
    cells = vertex_cells(full_v, grid)
    centre = grid.coords(cells + 0.5)
    seen = cells[np.linalg.norm(centre[:, :2], axis=1) > 0.75]
    holed_v, holed_f = weld_blocks(mesher(cells_to_masks(seen, grid)).values())
    assert not trimesh.Trimesh(holed_v, holed_f, process=False).is_watertight

    meshes, masks, stats = grow_regions(cells_to_masks(seen, grid), mesher, grid, iterations=32)
    v, f = weld_blocks(meshes.values())
    mesh = trimesh.Trimesh(v, f, process=False)
    assert mesh.is_watertight and mesh.euler_number == 2
    assert len(v) == len(full_v) and len(f) == len(full_f)
    assert 1 <= stats.iterations < 32  # stops once the surface has nowhere left to grow
    assert stats.cells_final > stats.cells_initial


def test_growing_is_bounded_by_the_iterations():
    fn = Torus((0.01, 0.02, -0.03), 1.1, 0.43)
    grid = BlockGrid(resolution=65, block_cells=16)
    mesher = dense_mesher(dense_values(fn, grid), grid)
    full = mesher(
        {
            tuple(b): np.ones(tuple(n - 1 for n in grid.block_shape(b)), bool)
            for b in grid.all_blocks()
        }
    )
    cells = vertex_cells(weld_blocks(full.values())[0], grid)
    seed = cells[:1]  # one seen cell: the torus grows from it by ~3 cells per iteration
    _, masks_1, s1 = grow_regions(cells_to_masks(seed, grid), mesher, grid, iterations=1)
    _, masks_4, s4 = grow_regions(cells_to_masks(seed, grid), mesher, grid, iterations=4)
    assert s1.iterations == 1 and s4.iterations == 4
    assert s1.cells_final < s4.cells_final
    assert masks_to_cells(masks_1, grid) <= masks_to_cells(masks_4, grid)

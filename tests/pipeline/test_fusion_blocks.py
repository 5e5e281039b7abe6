import numpy as np
import pytest
import trimesh

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera, look_at
from pipeline.contraction import contract, uncontract
from pipeline.errors import InputError
from pipeline.fusion_blocks import (
    block_keys,
    blocks_of_keys,
    coarse_pixels,
    contraction_scale,
    touched_blocks,
    unique_keys,
)
from pipeline.rays import project
from tests.pipeline.fusion_scenes import depth_maps, orbit, sphere


def test_contraction_scale_is_the_stretch_of_contract_along_a_direction():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(200, 3)) * 2.0
    dirs = rng.normal(size=(200, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    h = 1e-6
    numeric = np.linalg.norm(contract(points + h * dirs) - contract(points - h * dirs), axis=1)
    np.testing.assert_allclose(contraction_scale(points, dirs), numeric / (2 * h), rtol=1e-5)


def band_blocks(depth, camera, grid, mu):
    """Brute force: every grid point the view gives a band vote (|sdf| <= mu, contracted
    chord), and the blocks holding them."""
    index = np.stack(np.meshgrid(*[np.arange(grid.resolution)] * 3, indexing="ij"), -1)
    index = index.reshape(-1, 3)
    contracted = grid.lo + index * grid.voxel
    points = uncontract(contracted)
    rel = points - camera.centre
    z = rel @ camera.forward
    ahead = np.linalg.norm(contracted, axis=1) < 2 - 1e-3
    ahead &= z > 1e-9
    index, contracted, points, rel, z = (a[ahead] for a in (index, contracted, points, rel, z))
    pixel = np.floor(project(camera, points)[0]).astype(int)
    seen = np.all((pixel >= 0) & (pixel < [camera.width, camera.height]), axis=1)
    d = depth[pixel[seen, 1], pixel[seen, 0]]
    hit = np.isfinite(d)
    distance = np.linalg.norm(rel[seen][hit], axis=1)
    rays = rel[seen][hit] / distance[:, None]
    surface = camera.centre + rays * (d[hit] * distance / z[seen][hit])[:, None]  # on the ray
    chord = np.linalg.norm(contract(surface) - contracted[seen][hit], axis=1)
    in_band = index[seen][hit][chord <= mu]
    return len(in_band), np.unique(in_band // grid.block_cells, axis=0)


def test_touched_blocks_hold_every_voxel_in_a_truncation_band():
    grid = BlockGrid(33, 4, -1.0, 1.0)
    camera = orbit(1, 128, 96, elevations=(30,))[0]
    depth = depth_maps(sphere(), [camera])[0]
    mu = 3 * grid.voxel
    count, needed = band_blocks(depth, camera, grid, mu)
    touched = touched_blocks(depth, camera, grid, mu)
    assert count > 500
    assert {tuple(b) for b in needed} <= {tuple(b) for b in touched}
    assert len(touched) < 2.5 * len(needed)


def test_touched_blocks_hold_the_band_beyond_the_unit_ball():
    # Looking out from the centre of a world sphere of radius 1.6: the bands are contracted.
    grid = BlockGrid(65, 8, -2.0, 2.0)
    camera = Camera(40, 40, 40, 30, 80, 60, look_at(np.zeros(3), (1, 0.2, 0.1)))
    depth = depth_maps(trimesh.creation.icosphere(subdivisions=5, radius=1.6), [camera])[0]
    mu = 3 * grid.voxel
    count, needed = band_blocks(depth, camera, grid, mu)
    touched = touched_blocks(depth, camera, grid, mu)
    assert count > 500
    assert {tuple(b) for b in needed} <= {tuple(b) for b in touched}


def test_depth_maps_too_coarse_for_the_grid_are_refused():
    camera = orbit(1, 8, 6)[0]
    depth = depth_maps(sphere(), [camera])[0]
    fine = BlockGrid(513, 4, -1.0, 1.0)
    with pytest.raises(InputError, match="too coarse"):
        touched_blocks(depth, camera, fine, 3 * fine.voxel)
    # The fusion stage drops such pixels instead (unknown: no vote); at a coarser grid none are.
    coarse = coarse_pixels(depth, camera, fine, 3 * fine.voxel)
    assert coarse.any() and not coarse[~np.isfinite(depth)].any()
    kept = np.where(coarse, 0.0, depth)
    touched_blocks(kept, camera, fine, 3 * fine.voxel)  # no longer refused
    assert not coarse_pixels(depth, camera, BlockGrid(65, 8, -1.0, 1.0), 3 / 32).any()


def test_block_keys_round_trip_and_unique_keys_sort():
    grid = BlockGrid(129, 8)
    rng = np.random.default_rng(0)
    blocks = rng.integers(0, grid.blocks_per_axis, (1000, 3))
    np.testing.assert_array_equal(blocks_of_keys(block_keys(blocks, grid), grid), blocks)
    dense = rng.integers(0, 500, 2000)  # a bitmap
    sparse = rng.integers(0, 1 << 40, 2000)  # a sort
    for keys in (dense, sparse):
        np.testing.assert_array_equal(unique_keys(keys), np.unique(keys))

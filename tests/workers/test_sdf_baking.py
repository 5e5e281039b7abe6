import jax
import numpy as np
import pytest
import ray
import trimesh

from pipeline.analytic_sdf import Sphere
from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import march_block, weld_blocks
from pipeline.cameras import Camera, look_at
from pipeline.config import MeshConfig, preset
from pipeline.region_growing import cells_to_masks, grow_regions, vertex_cells
from pipeline.sdf_training import build_specs, init_params
from workers.artifact_store import open_store
from workers.sdf_baking import StoreMesher, evaluate_on_ray, visibility_on_ray

SPHERE = Sphere((0.021, -0.013, 0.034), 1.213)


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def test_stored_blocks_mesh_and_grow_into_the_dense_mesh(tmp_path):
    store = open_store(tmp_path.as_uri())
    grid = BlockGrid(resolution=65, block_cells=16)
    index, figures = evaluate_on_ray(
        SPHERE,
        grid,
        MeshConfig(lipschitz=1.0, iso_level=0.0),
        store.url,
        "jobs/j/grid/values/",
        blocks_per_task=5,
    )
    assert 0 < len(index) < grid.num_blocks and figures.tasks == -(-len(index) // 5)
    assert figures.points_evaluated < grid.resolution**3 / 2

    dense = SPHERE(
        grid.coords(np.stack(np.meshgrid(*[np.arange(65)] * 3, indexing="ij"), -1).reshape(-1, 3))
    ).reshape((65,) * 3)
    full = []
    for b in grid.all_blocks():
        s = tuple(
            slice(o, o + n) for o, n in zip(grid.block_origin(b), grid.block_shape(b), strict=True)
        )
        full.append(march_block(dense[s], tuple(grid.block_origin(b)), 0.0))
    full_v, full_f = weld_blocks(full)

    cells = vertex_cells(full_v, grid)
    seen = cells[np.linalg.norm(grid.coords(cells + 0.5)[:, :2], axis=1) > 0.75]  # a hole
    mesher = StoreMesher(grid, store.url, index, 0.0)
    meshes, _, stats = grow_regions(cells_to_masks(seen, grid), mesher, grid, iterations=32)
    v, f = weld_blocks(meshes.values())
    assert trimesh.Trimesh(v, f, process=False).is_watertight
    assert len(v) == len(full_v) and len(f) == len(full_f)
    assert mesher.figures.tasks > 0 and stats.iterations >= 1


def test_the_views_see_the_initial_ball_from_their_side():
    config = preset("tiny").field
    specs = build_specs(config, background=(1.0, 1.0, 1.0))
    params = init_params(jax.random.PRNGKey(0), specs)
    cameras = [
        Camera(
            fx=30.0,
            fy=30.0,
            cx=12.0,
            cy=12.0,
            width=24,
            height=24,
            c2w=look_at(np.array(eye, float), np.zeros(3)),
        )
        for eye in ([0, -3, 0], [0, 3, 0], [3, 0, 0])
    ]
    grid = BlockGrid(resolution=97, block_cells=32)
    cells, figures = visibility_on_ray(
        params, specs, config, cameras, grid, MeshConfig(), views_per_task=1
    )
    assert figures.tasks == 3
    centres = grid.coords(cells + 0.5)
    assert np.all(np.abs(np.linalg.norm(centres, axis=1) - config.init_radius) < 0.1)
    assert (centres[:, 1] < -0.3).any() and (centres[:, 1] > 0.3).any()
    assert (centres[:, 0] > 0.3).any() and not (centres[:, 0] < -0.45).any()  # nobody at -x

import jax
import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera, look_at
from pipeline.config import preset
from pipeline.rays import camera_rays
from pipeline.sdf_field import sdf_and_features
from pipeline.sdf_grid import FieldSdf
from pipeline.sdf_training import build_specs, init_params
from pipeline.visibility_mask import cells_of, visible_cells

CONFIG = preset("tiny").field


def initial_field():
    specs = build_specs(CONFIG, background=(1.0, 1.0, 1.0))  # masked: one ball, no dome
    return init_params(jax.random.PRNGKey(0), specs), specs


def test_field_sdf_equals_the_field_and_is_the_initial_ball():
    params, specs = initial_field()
    fn = FieldSdf(params["field"], specs.field, chunk=1024)
    z = np.random.default_rng(0).uniform(-1.5, 1.5, size=(3000, 3)).astype(np.float32)
    want = np.asarray(sdf_and_features(params["field"], specs.field, z)[0])
    np.testing.assert_allclose(fn(z), want, atol=1e-5)
    np.testing.assert_allclose(fn(z), np.linalg.norm(z, axis=1) - CONFIG.init_radius, atol=0.05)


def test_cells_of_puts_points_in_the_cell_holding_them():
    grid = BlockGrid(resolution=33, block_cells=8)
    index = np.array([[0, 0, 0], [5, 6, 7], [31, 31, 31]])
    z = grid.coords(index + 0.25)
    assert np.array_equal(cells_of(z, grid), index)
    assert np.array_equal(cells_of(np.full((1, 3), 2.5), grid), [[31, 31, 31]])


def test_a_camera_sees_the_near_side_of_the_ball_only():
    params, specs = initial_field()
    camera = Camera(
        fx=40.0,
        fy=40.0,
        cx=16.0,
        cy=16.0,
        c2w=look_at(np.array([0.0, -3.0, 0.0]), np.zeros(3)),
        width=32,
        height=32,
    )
    origins, dirs = camera_rays(camera)
    grid = BlockGrid(resolution=129, block_cells=32)
    cells = visible_cells(params, specs, CONFIG, origins, dirs, grid)
    centres = grid.coords(cells + 0.5)
    radius = np.linalg.norm(centres, axis=1)
    assert len(cells) > 100
    # Near the ball's surface (within the last beta's reach and a cell) ...
    assert np.all(np.abs(radius - CONFIG.init_radius) < 0.1)
    # ... and on the side facing the camera at y = -3.
    assert np.all(centres[:, 1] < 0.05)

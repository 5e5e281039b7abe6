"""The SfM points' neighbourhood as the SDF field's starting shape (pipeline/point_shape.py)."""

import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial.distance import cdist

from pipeline.checkpoints import from_bytes, to_bytes
from pipeline.config import preset
from pipeline.contraction import contract
from pipeline.point_shape import BLEND, CAP, distance_grid, grid_points, sample_grid
from pipeline.ray_batches import pixel_set
from pipeline.sdf_field import sdf_and_features
from pipeline.sdf_training import build_specs, frozen_inputs, init_params, train_sdf_field
from tests.pipeline.test_sdf_training import sphere_scene


def test_the_distance_grid_equals_brute_force():
    rng = np.random.default_rng(0)
    points = rng.normal(0.0, 1.2, (60, 3))  # some beyond the unit ball: contracted first
    grid = distance_grid(points, 12, 0.05, ball_radius=0.5)
    z = grid_points(12).reshape(-1, 3)
    shape = np.minimum(cdist(z, contract(points, np)).min(axis=1), CAP) - 0.05
    ball = np.linalg.norm(z, axis=1) - 0.5
    inner, outer = BLEND  # the points' shape inside, the ball outside, linear between
    weight = np.clip((np.linalg.norm(z, axis=1) - inner) / (outer - inner), 0.0, 1.0)
    brute = (1.0 - weight) * shape + weight * ball
    assert 0 < np.mean(weight == 0) < 1 and 0 < np.mean(weight == 1) < 1  # both parts tested
    np.testing.assert_allclose(grid.reshape(-1), brute, atol=1e-5)
    # Without points the grid is the ball.
    ball = distance_grid(None, 12, 0.05, ball_radius=0.5).reshape(-1)
    np.testing.assert_allclose(ball, np.linalg.norm(z, axis=1) - 0.5, atol=1e-5)


def test_trilinear_sampling_is_exact_on_a_linear_field_and_gives_its_gradient():
    coefficients = np.array([0.3, -0.7, 1.1], np.float32)
    grid = jnp.asarray(grid_points(9) @ coefficients + 0.2)
    z = jnp.asarray(np.random.default_rng(1).uniform(-1.9, 1.9, (200, 3)), jnp.float32)
    np.testing.assert_allclose(sample_grid(grid, z), z @ coefficients + 0.2, atol=1e-5)
    gradient = jax.grad(lambda p: jnp.sum(sample_grid(grid, p)))(z)
    np.testing.assert_allclose(gradient, np.broadcast_to(coefficients, (200, 3)), atol=1e-4)


def unbounded_config():
    config = preset("tiny").field
    return config.model_copy(update={"point_shape_grid": 32, "point_shape_radius": 0.1})


def test_the_field_starts_around_the_points_and_empty_between_them():
    """Two clusters of points inside the starting ball: the field starts inside near each,
    and outside halfway between them, where the ball would have been solid."""
    config = unbounded_config()
    specs = build_specs(config, background=None)
    clusters = np.array([[-0.3, 0.0, 0.0], [0.3, 0.0, 0.0]])
    points = np.repeat(clusters, 20, axis=0) + np.random.default_rng(2).normal(0, 0.01, (40, 3))
    frozen = frozen_inputs(points, config, specs)
    params = init_params(jax.random.PRNGKey(0), specs)
    assert "shape" in params["field"]  # the ball, for a field without points
    params["field"]["shape"] = frozen["shape"]
    f, _ = sdf_and_features(params["field"], specs.field, jnp.asarray([*clusters, [0, 0, 0]]))
    assert f[0] < 0 and f[1] < 0 and f[2] > 0.1
    ball, _ = sdf_and_features(
        init_params(jax.random.PRNGKey(0), specs)["field"], specs.field, jnp.zeros((1, 3))
    )
    assert ball[0] < -0.3  # the ball |z| - 0.5, sampled on the 32^3 grid


def test_the_trained_field_carries_its_shape_and_reloads_from_the_template():
    images, cameras = sphere_scene(count=4, size=16)
    config = unbounded_config().model_copy(update={"steps": 4, "batch_rays": 64, "far": 6.0})
    points = np.random.default_rng(3).normal(0, 0.3, (50, 3))
    result = train_sdf_field(pixel_set(images, cameras), config, None, points=points)
    specs = build_specs(config, None)
    expected = frozen_inputs(points, config, specs)["shape"]
    for level in [result.params["field"], *result.params["proposals"]]:
        np.testing.assert_array_equal(level["shape"], expected)
    # What the grid stage does with params.npz: the init template has the same layout.
    template = init_params(jax.random.PRNGKey(0), specs)
    _, loaded = from_bytes(template, to_bytes(result.params, config.steps))
    np.testing.assert_array_equal(loaded["field"]["shape"], expected)

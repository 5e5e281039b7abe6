"""BOG's proposal stage: a tiny Zip-NeRF-style density field on an analytic sphere fits the
photos, and its proposal levels learn to cover the final weights."""

import jax
import numpy as np

from pipeline.config import preset
from pipeline.density_training import (
    DensityModel,
    build_density_specs,
    grid_decay_loss,
    init_density_params,
    render_density_image,
    train_density_field,
)
from pipeline.field_training import grid_spec, psnr
from pipeline.ray_batches import pixel_set, sample_batch
from tests.pipeline.test_sdf_training import sphere_scene

WHITE = (1.0, 1.0, 1.0)


def test_density_field_fits_and_its_proposals_follow():
    images, cameras = sphere_scene(count=6, size=24)
    config = preset("tiny").proposal.model_copy(
        update={"steps": 150, "batch_rays": 256, "far": 6.0, "log_every": 50}
    )
    specs = build_density_specs(config, WHITE)
    start = render_density_image(
        init_density_params(jax.random.PRNGKey(0), specs), specs, config, cameras[1]
    )
    result = train_density_field(pixel_set(images, cameras), config, WHITE)
    end = render_density_image(result.params, result.specs, config, cameras[1])
    assert psnr(end["rgb"], images[1]) > psnr(start["rgb"], images[1]) + 5.0
    first, last = result.history[0].parts, result.history[-1].parts
    assert last["mse"] < 0.5 * first["mse"]
    assert last["interlevel"] < first["interlevel"]
    # The sphere is opaque where the photo shows it and empty around it.
    hit = images[1].min(axis=-1) < 0.99
    assert end["acc"][hit].mean() > 0.8 and end["acc"][~hit].mean() < 0.3
    assert np.all(np.isfinite(end["depth"]))


def test_grid_decay_is_the_sum_of_each_levels_mean_square():
    spec = grid_spec(preset("tiny").proposal.grid)
    tables = jax.random.normal(jax.random.PRNGKey(3), (sum(spec.table_sizes), spec.features))
    bounds = np.cumsum((0, *spec.table_sizes))
    rows = np.asarray(tables)
    brute = sum(float(np.mean(rows[a:b] ** 2)) for a, b in zip(bounds, bounds[1:], strict=False))
    assert len(spec.table_sizes) > 1 and len(set(spec.table_sizes)) > 1
    np.testing.assert_allclose(float(grid_decay_loss(tables, spec)), brute, rtol=1e-5)


def test_the_regularisers_enter_the_loss_with_their_weights():
    images, cameras = sphere_scene(count=2, size=16)
    config = preset("tiny").proposal.model_copy(
        update={"far": 6.0, "distortion_weight": 0.5, "grid_decay": 2.0}
    )
    batch = sample_batch(jax.random.PRNGKey(1), pixel_set(images, cameras), 64)
    model = DensityModel(build_density_specs(config, WHITE), config)
    params = init_density_params(jax.random.PRNGKey(0), model.specs)
    loss, parts = jax.jit(model.loss)(params, None, batch, jax.random.PRNGKey(2), 0.5)
    assert parts["distortion"] > 0 and parts["grid_decay"] > 0
    expected = (
        parts["mse"]
        + config.interlevel_weight * parts["interlevel"]
        + 0.5 * parts["distortion"]
        + 2.0 * parts["grid_decay"]
    )
    np.testing.assert_allclose(float(loss), float(expected), rtol=1e-5)

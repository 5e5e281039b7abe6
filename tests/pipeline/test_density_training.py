"""BOG's proposal stage: a tiny Zip-NeRF-style density field on an analytic sphere fits the
photos, and its proposal levels learn to cover the final weights."""

import jax
import numpy as np

from pipeline.config import preset
from pipeline.density_training import (
    build_density_specs,
    init_density_params,
    render_density_image,
    train_density_field,
)
from pipeline.field_training import psnr
from pipeline.ray_batches import pixel_set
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

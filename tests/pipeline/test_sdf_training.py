"""A tiny CPU training run: the loss falls, a killed run resumes to the same parameters."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from pipeline.cameras import Camera, look_at
from pipeline.checkpoints import DirectorySink
from pipeline.config import preset
from pipeline.contraction import contract
from pipeline.ray_batches import pixel_set, sample_batch
from pipeline.rays import camera_rays
from pipeline.sdf_field import sdf_and_features
from pipeline.sdf_training import (
    build_specs,
    init_params,
    loss_fn,
    point_loss,
    psnr,
    render_image,
    train_sdf_field,
)


def sphere_scene(count=6, size=24, radius=0.5, centre=(0.0, 0.0, 0.0)):
    """Analytic images of a shaded sphere on white: quick ground truth."""
    images, cameras = [], []
    for k in range(count):
        a = 2 * np.pi * k / count
        eye = [2.5 * np.cos(a), 2.5 * np.sin(a), 0.8]
        cam = Camera(size, size, size / 2, size / 2, size, size, look_at(eye, [0, 0, 0]))
        o, d = camera_rays(cam)
        o = o - np.asarray(centre)
        b = np.sum(o * d, -1)
        disc = b**2 - (np.sum(o * o, -1) - radius**2)
        hit = disc > 0
        t = -b - np.sqrt(np.maximum(disc, 0))
        normal = (o + t[..., None] * d) / radius
        shade = 0.3 + 0.7 * np.clip(normal @ np.array([0.3, 0.5, 0.8]), 0, 1)
        image = np.where(hit[..., None], shade[..., None] * np.array([0.9, 0.4, 0.2]), 1.0)
        images.append(image.astype(np.float32))
        cameras.append(cam)
    return images, cameras


@pytest.fixture(scope="module")
def tiny_config():
    config = preset("tiny").field
    return config.model_copy(
        update={
            "steps": 100,
            "batch_rays": 256,
            "warmup_steps": 5,
            "log_every": 20,
            "checkpoint_every": 50,
            "far": 6.0,
        }
    )


def test_batches_cover_the_pixels():
    images, cameras = sphere_scene()
    pixels = pixel_set(images, cameras)
    batch = sample_batch(jax.random.PRNGKey(0), pixels, 512)
    np.testing.assert_allclose(np.linalg.norm(batch.dirs, axis=-1), 1.0, atol=1e-5)
    assert batch.rgb.shape == (512, 3) and float(batch.rgb.max()) <= 1.0


def test_training_fits_and_resume_is_exact(tiny_config, tmp_path):
    images, cameras = sphere_scene()
    pixels = pixel_set(images, cameras)
    white = (1.0, 1.0, 1.0)
    specs = build_specs(tiny_config, white)
    start = render_image(init_params(jax.random.PRNGKey(3), specs), specs, tiny_config, cameras[1])
    full = train_sdf_field(pixels, tiny_config, white, seed=3)
    end = render_image(full.params, full.specs, tiny_config, cameras[1])
    assert psnr(end["rgb"], images[1]) > psnr(start["rgb"], images[1]) + 3.0
    assert np.all(np.isfinite(end["depth"])) and end["normal"].shape == (24, 24, 3)
    # A run killed after 50 steps and resumed from its checkpoint ends where the full run did.
    sink = DirectorySink(tmp_path / "ckpt")
    first = train_sdf_field(pixels, tiny_config, white, seed=3, checkpoints=sink, stop_after=50)
    assert first.history[-1].step == 50
    resumed = train_sdf_field(pixels, tiny_config, white, seed=3, checkpoints=sink)
    assert resumed.resumed_from == 50
    leaves = zip(
        jax.tree_util.tree_leaves(full.params),
        jax.tree_util.tree_leaves(resumed.params),
        strict=True,
    )
    for a, b in leaves:
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-5, atol=1e-6)


def test_the_surface_moves_to_where_the_photos_put_it():
    """Starting from the ball |x| = 0.5, the zero level set ends near an off-centre sphere of
    radius 0.8: the photometric loss moves geometry, not only colour."""
    radius, centre = 0.8, np.array([0.2, 0.0, 0.0])
    images, cameras = sphere_scene(count=12, size=32, radius=radius, centre=centre)
    config = preset("tiny").field.model_copy(update={"steps": 400, "far": 6.0, "log_every": 400})
    result = train_sdf_field(pixel_set(images, cameras), config, (1.0, 1.0, 1.0))
    directions = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    r = np.linspace(0.0, 1.5, 601)
    points = centre + r[None, :, None] * directions[:, None, :]
    z = contract(jnp.asarray(points, jnp.float32), xp=jnp)  # the field lives in contracted space
    f, _ = sdf_and_features(result.params["field"], result.specs.field, z)
    crossing = r[np.argmax(np.asarray(f) > 0, axis=1)]
    np.testing.assert_allclose(crossing, radius, atol=0.08)


def test_sfm_points_pull_every_levels_zero_set_through_them(tiny_config):
    """The point loss alone, minimised, puts f = 0 at the points for the field and each proposal
    level, also where the points lie beyond the unit ball (contracted) and far outside the
    starting ball; the training loss carries it as one more weighted part."""
    rng = np.random.default_rng(0)
    xy = rng.uniform(-2.0, 2.0, (256, 2))  # a ground plane out to twice the unit ball
    points = jnp.asarray(np.concatenate([xy, np.full((256, 1), -0.4)], axis=1), jnp.float32)
    specs = build_specs(tiny_config, None)  # unbounded: ball and far dome
    params = init_params(jax.random.PRNGKey(0), specs)
    z = contract(points, xp=jnp)
    levels = [("field", lambda p: (p["field"], specs.field))] + [
        (f"proposal {k}", lambda p, k=k: (p["proposals"][k], specs.proposals[k]))
        for k in range(len(specs.proposals))
    ]

    def mean_abs_f(p):
        return {
            name: float(jnp.mean(jnp.abs(sdf_and_features(*get(p), z)[0]))) for name, get in levels
        }

    assert min(mean_abs_f(params).values()) > 0.2
    optimizer = optax.adam(1e-2)
    state = optimizer.init(params)

    @jax.jit
    def step(params, state):
        grads = jax.grad(point_loss)(params, specs, points)
        updates, state = optimizer.update(grads, state)
        return optax.apply_updates(params, updates), state

    for _ in range(150):
        params, state = step(params, state)
    assert max(mean_abs_f(params).values()) < 0.03, mean_abs_f(params)

    images, cameras = sphere_scene()
    batch = sample_batch(jax.random.PRNGKey(1), pixel_set(images, cameras), 64)
    key = jax.random.PRNGKey(2)
    loss = jax.jit(loss_fn, static_argnums=(1, 2))
    with_points, parts = loss(params, specs, tiny_config, batch, key, 0.5, points)
    without, parts_without = loss(params, specs, tiny_config, batch, key, 0.5, None)
    assert "points" in parts and "points" not in parts_without
    np.testing.assert_allclose(
        with_points - without, tiny_config.point_weight * parts["points"], rtol=1e-4, atol=1e-7
    )

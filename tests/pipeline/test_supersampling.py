"""BOG's supersampled batches: 16 sub-rays per pixel, one in each cell of a 4 x 4 grid over the
pixel's footprint, the pixel's colour as the target; and supersampled image rendering."""

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.cameras import Camera, look_at
from pipeline.field_training import render_image
from pipeline.ray_batches import pixel_set, sample_supersampled_batch
from pipeline.rays import camera_rays, project


def cameras_and_images():
    cams, images = [], []
    rng = np.random.default_rng(0)
    for k in range(3):
        eye = [2.0 * np.cos(k), 2.0 * np.sin(k), 0.5]
        cams.append(Camera(11.0, 12.0, 6.1, 4.9, 12, 10, look_at(eye, [0, 0, 0])))
        images.append(rng.uniform(0, 1, (10, 12, 3)).astype(np.float32))
    return cams, images


def test_sub_rays_cover_each_stratum_of_the_pixel_footprint_once():
    cams, images = cameras_and_images()
    pixels = pixel_set(images, cams)
    batch = sample_supersampled_batch(jax.random.PRNGKey(0), pixels, 200, 16)
    assert batch.origins.shape == batch.dirs.shape == (200, 16, 3) and batch.rgb.shape == (200, 3)
    np.testing.assert_allclose(np.linalg.norm(batch.dirs, axis=-1), 1.0, atol=1e-5)
    # Recover which pixel each batch row is by its colour (random colours are distinct).
    flat = np.concatenate([np.round(im * 255).reshape(-1, 3) for im in images])
    corners = np.concatenate(
        [np.stack(np.meshgrid(np.arange(12), np.arange(10)), -1).reshape(-1, 2)] * 3
    )
    views = np.repeat(np.arange(3), 120)
    rgb = np.round(np.asarray(batch.rgb) * 255)
    for row in range(200):
        index = int(np.argmin(np.abs(flat - rgb[row]).sum(-1)))
        cam = cams[views[index]]
        points = np.asarray(batch.origins[row] + 3.0 * batch.dirs[row], np.float64)
        uv, _ = project(cam, points)
        local = uv - corners[index]
        assert np.all((local > -1e-4) & (local < 1 + 1e-4)), row
        cells = np.floor(np.clip(local, 0, 1 - 1e-6) * 4).astype(int)
        assert len({tuple(c) for c in cells}) == 16, row  # one sub-ray per stratum


def test_jitter_differs_between_keys():
    cams, images = cameras_and_images()
    pixels = pixel_set(images, cams)
    a = sample_supersampled_batch(jax.random.PRNGKey(1), pixels, 64, 16)
    b = sample_supersampled_batch(jax.random.PRNGKey(2), pixels, 64, 16)
    assert not np.allclose(np.asarray(a.dirs), np.asarray(b.dirs))


def test_supersampled_render_is_the_mean_of_its_sub_rays():
    """A 'field' whose colour is the ray direction: a pixel's supersampled colour is the mean
    direction over its 4 x 4 strata centres."""
    cam = cameras_and_images()[0][0]

    def render(origins, dirs):
        return {"rgb": dirs, "acc": jnp.ones(dirs.shape[0])}

    one = render_image(render, cam, chunk=64)
    sixteen = render_image(render, cam, chunk=64, subrays=16)
    assert one["rgb"].shape == sixteen["rgb"].shape == (10, 12, 3)
    _, dirs = camera_rays(cam, 16)
    np.testing.assert_allclose(sixteen["rgb"], dirs.mean(axis=2), atol=1e-5)
    _, centre = camera_rays(cam)
    np.testing.assert_allclose(one["rgb"], centre, atol=1e-6)

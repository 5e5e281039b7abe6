"""The ray generator: rays pass through the pixels they were made for."""

import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.cameras import Camera, look_at
from pipeline.rays import (
    camera_rays,
    image_uv,
    pixel_rays,
    project,
    stack_cameras,
    subpixel_offsets,
)


def make_camera() -> Camera:
    return Camera(120.0, 110.0, 40.3, 30.1, 80, 60, look_at([2.0, -3.0, 1.5], [0.1, 0.2, 0.0]))


def test_subpixel_offsets_are_stratified():
    offsets = subpixel_offsets(16)
    assert offsets.shape == (16, 2)
    np.testing.assert_allclose(offsets.mean(axis=0), [0.5, 0.5])
    cells = np.floor(offsets * 4).astype(int)
    assert len({tuple(c) for c in cells}) == 16  # one offset in each of the 4 x 4 cells
    np.testing.assert_array_equal(subpixel_offsets(1), [[0.5, 0.5]])
    with pytest.raises(ValueError):
        subpixel_offsets(8)


def test_rays_reproject_to_their_pixels():
    camera = make_camera()
    origins, dirs = camera_rays(camera, subrays=4)
    assert dirs.shape == (60, 80, 4, 3)
    np.testing.assert_allclose(np.linalg.norm(dirs, axis=-1), 1.0, atol=1e-12)
    points = (origins + 2.7 * dirs).reshape(-1, 3)
    uv, depth = project(camera, points)
    np.testing.assert_allclose(uv, image_uv(80, 60, subpixel_offsets(4)).reshape(-1, 2), atol=1e-9)
    assert np.all(depth > 0)


def test_centre_ray_is_the_viewing_direction():
    camera = make_camera()
    intrinsics, c2w = stack_cameras([camera])
    _, d = pixel_rays(intrinsics[0], c2w[0], np.array([camera.cx, camera.cy]))
    np.testing.assert_allclose(d, camera.forward, atol=1e-12)


def test_numpy_and_jax_agree_with_batched_cameras():
    cameras = [make_camera(), make_camera().with_pose(look_at([0, 3, 3], [0, 0, 0]))]
    intrinsics, c2w = stack_cameras(cameras)
    rng = np.random.default_rng(0)
    index = rng.integers(0, 2, size=100)
    uv = rng.uniform(0, 60, size=(100, 2))
    o_np, d_np = pixel_rays(intrinsics[index], c2w[index], uv)
    o_j, d_j = pixel_rays(
        jnp.asarray(intrinsics[index]), jnp.asarray(c2w[index]), jnp.asarray(uv), xp=jnp
    )
    np.testing.assert_allclose(np.asarray(d_j), d_np, atol=1e-5)
    np.testing.assert_allclose(np.asarray(o_j), o_np, atol=1e-5)

"""Training rays: every training pixel of a dataset, sampled uniformly in random batches.

`PixelSet` keeps the pixels compact (uint8 colour, camera index, integer pixel corner) and the
cameras as arrays; rays are generated inside the jitted step with the one ray generator
(rays.pixel_rays) at a uniformly jittered position inside the pixel, so the field is trained on
the pixel's box-filtered colour. BOG's supersampling (`sample_supersampled_batch`) instead
casts S sub-rays per pixel, one uniformly jittered inside each cell of a sqrt(S) x sqrt(S)
grid over the pixel's footprint (rays.jittered_offsets), and trains their mean colour.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.cameras import Camera
from pipeline.rays import jittered_offsets, pixel_rays, stack_cameras


class PixelSet(NamedTuple):
    """Flat training pixels: rgb [P, 3] uint8, camera [P] int32, corner [P, 2] int32 (u, v);
    intrinsics [N, 4] and c2w [N, 3, 4] of the N cameras."""

    rgb: jax.Array
    camera: jax.Array
    corner: jax.Array
    intrinsics: jax.Array
    c2w: jax.Array


class RayBatch(NamedTuple):
    """origins, unit directions [R, 3] (or [R, S, 3]: S sub-rays per pixel) and target colours
    [R, 3], float32."""

    origins: jax.Array
    dirs: jax.Array
    rgb: jax.Array


def pixel_set(images: list[np.ndarray], cameras: list[Camera]) -> PixelSet:
    """All pixels of float [H, W, 3] images in [0, 1] with their cameras."""
    rgb, camera, corner = [], [], []
    for index, image in enumerate(images):
        height, width = image.shape[:2]
        v, u = np.mgrid[0:height, 0:width]
        rgb.append(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8).reshape(-1, 3))
        camera.append(np.full(height * width, index, dtype=np.int32))
        corner.append(np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.int32))
    intrinsics, c2w = stack_cameras(cameras)
    return PixelSet(
        jnp.asarray(np.concatenate(rgb)),
        jnp.asarray(np.concatenate(camera)),
        jnp.asarray(np.concatenate(corner)),
        jnp.asarray(intrinsics, dtype=jnp.float32),
        jnp.asarray(c2w, dtype=jnp.float32),
    )


def sample_batch(key, pixels: PixelSet, count: int) -> RayBatch:
    """`count` pixels drawn uniformly with replacement, one jittered ray through each."""
    k_index, k_jitter = jax.random.split(key)
    index = jax.random.randint(k_index, (count,), 0, pixels.rgb.shape[0])
    cam = pixels.camera[index]
    uv = pixels.corner[index].astype(jnp.float32) + jax.random.uniform(k_jitter, (count, 2))
    origins, dirs = pixel_rays(pixels.intrinsics[cam], pixels.c2w[cam], uv, xp=jnp)
    return RayBatch(origins, dirs, pixels.rgb[index].astype(jnp.float32) / 255.0)


def sample_supersampled_batch(key, pixels: PixelSet, count: int, subrays: int) -> RayBatch:
    """`count` pixels drawn uniformly with replacement, each as `subrays` sub-rays: origins and
    dirs [count, subrays, 3], one ray jittered inside each of the sqrt(S) x sqrt(S) strata of
    the pixel's footprint; rgb [count, 3] is the pixel's colour (the sub-rays' mean target)."""
    k_index, k_jitter = jax.random.split(key)
    index = jax.random.randint(k_index, (count,), 0, pixels.rgb.shape[0])
    cam = pixels.camera[index]
    offsets = jittered_offsets(k_jitter, (count,), subrays)
    uv = pixels.corner[index].astype(jnp.float32)[:, None, :] + offsets
    origins, dirs = pixel_rays(
        pixels.intrinsics[cam][:, None], pixels.c2w[cam][:, None], uv, xp=jnp
    )
    return RayBatch(origins, dirs, pixels.rgb[index].astype(jnp.float32) / 255.0)

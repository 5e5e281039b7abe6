"""The one ray generator: pixels (with sub-pixel offsets) to world-space rays.

Terms: `uv` are continuous pixel coordinates (u = column, v = row; pixel (i, j) covers
[i, i+1) x [j, j+1), its centre at +0.5); `intrinsics` are (fx, fy, cx, cy); `c2w` are OpenCV
camera-to-world matrices (see cameras.py). Directions are unit vectors, so a ray parameter t is
the distance from the camera centre.

Every function takes an array namespace `xp` (numpy by default, `jax.numpy` inside jitted code),
so training, the rasteriser and evaluation generate rays the same way.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.cameras import Camera


def subpixel_offsets(count: int) -> np.ndarray:
    """[count, 2] stratified offsets inside a pixel, in [0, 1)^2.

    `count` must be a perfect square: a sqrt(count) x sqrt(count) grid of cell centres
    (count=1 is the pixel centre; BOG's 16 sub-rays are a 4 x 4 grid).
    """
    side = int(round(np.sqrt(count)))
    if side * side != count or count < 1:
        raise ValueError(f"sub-ray count must be a positive perfect square, got {count}")
    cells = (np.arange(side) + 0.5) / side
    du, dv = np.meshgrid(cells, cells, indexing="xy")
    return np.stack([du.ravel(), dv.ravel()], axis=-1)


def jittered_offsets(key, shape: tuple[int, ...], count: int):
    """[*shape, count, 2] offsets: one uniform sample inside each of `count` strata (JAX).

    The stochastic counterpart of `subpixel_offsets` for training; `key` is a JAX PRNG key.
    """
    import jax

    side = int(round(np.sqrt(count)))
    base = subpixel_offsets(count) - 0.5 / side  # lower corner of each stratum
    jitter = jax.random.uniform(key, (*shape, count, 2)) / side
    return base + jitter


def stack_cameras(cameras: Sequence[Camera]) -> tuple[np.ndarray, np.ndarray]:
    """Cameras as arrays: intrinsics [N, 4] (fx, fy, cx, cy) and c2w [N, 3, 4]."""
    intrinsics = np.array([[c.fx, c.fy, c.cx, c.cy] for c in cameras], dtype=np.float64)
    c2w = np.stack([c.c2w for c in cameras])
    return intrinsics, c2w


def pixel_rays(intrinsics, c2w, uv, xp=np):
    """World-space rays through continuous pixel positions.

    Args:
      intrinsics: [..., 4] (fx, fy, cx, cy), broadcastable against `uv`'s leading dims.
      c2w: [..., 3, 4] camera-to-world, broadcastable likewise.
      uv: [..., 2] pixel coordinates (centre of pixel (i, j) is (i + 0.5, j + 0.5)).
      xp: the array namespace (numpy or jax.numpy).
    Returns:
      origins [..., 3] and unit directions [..., 3].
    """
    fx, fy, cx, cy = (intrinsics[..., k] for k in range(4))
    cam_dirs = xp.stack(
        [(uv[..., 0] - cx) / fx, (uv[..., 1] - cy) / fy, xp.ones_like(uv[..., 0])], axis=-1
    )
    dirs = xp.sum(c2w[..., :3, :3] * cam_dirs[..., None, :], axis=-1)
    dirs = dirs / xp.linalg.norm(dirs, axis=-1, keepdims=True)
    origins = xp.broadcast_to(c2w[..., :3, 3], dirs.shape)
    return origins, dirs


def image_uv(width: int, height: int, offsets: np.ndarray | None = None) -> np.ndarray:
    """Pixel positions of a whole image: [height, width, 2], or [height, width, S, 2] with
    `offsets` [S, 2] (sub-rays); without offsets, pixel centres."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    corners = np.stack([u, v], axis=-1)
    if offsets is None:
        return corners + 0.5
    return corners[:, :, None, :] + np.asarray(offsets)[None, None]


def camera_rays(camera: Camera, subrays: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """All rays of an image: origins and directions [H, W, 3], or [H, W, S, 3] for S > 1."""
    offsets = None if subrays == 1 else subpixel_offsets(subrays)
    uv = image_uv(camera.width, camera.height, offsets)
    intrinsics, c2w = stack_cameras([camera])
    return pixel_rays(intrinsics[0], c2w[0], uv)


def project(camera: Camera, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points [N, 3] to pixel positions [N, 2] and depths along the camera's z [N]."""
    w2c = camera.w2c
    cam = points @ w2c[:, :3].T + w2c[:, 3]
    depth = cam[:, 2]
    uv = np.stack(
        [camera.fx * cam[:, 0] / depth + camera.cx, camera.fy * cam[:, 1] / depth + camera.cy],
        axis=-1,
    )
    return uv, depth

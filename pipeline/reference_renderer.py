"""The reference renderer: what the viewer's fragment shader draws, in Python, for any camera.

It renders a `BakedAsset` (pipeline/baked_asset.py) as read back from the exported file, so
every 8-bit rounding the file made is in the picture: the rasteriser (pipeline/rasteriser.py)
finds each pixel centre's face and barycentrics, the per-vertex codes (value / 255) are
interpolated there as a GPU interpolates normalised attributes, and the spherical Gaussians are
evaluated along the pixel's view direction (pipeline/spherical_gaussians.shade), lobe 0 only on
far faces. Pixels that hit nothing get the asset's clear colour. `kiln eval` and the evaluate
stage score these images against held-out photos.

A `TexturedAsset` (pipeline/textured_asset.py, BOG's triplanes + voxels) is drawn as its
viewer's shader draws it: at each pixel centre the barycentric blend of the face's vertices is
contracted, the uint8 textures are sampled there (value / 255, GL LINEAR + CLAMP_TO_EDGE),
summed and decoded (pipeline/volume_textures.py), and all lobes are evaluated. `shade_raster`,
`render_views` and `render_supersampled` take either asset type.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import replace
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.baked_asset import BakedAsset
from pipeline.cameras import Camera
from pipeline.rasteriser import Raster, rasterise
from pipeline.raycast import RayCaster
from pipeline.rays import camera_rays, subpixel_offsets
from pipeline.spherical_gaussians import interpolate, lobe_mask, shade
from pipeline.textured_asset import TexturedAsset
from pipeline.volume_textures import byte_texel, shade_points, surface_points


@jax.jit
def _shade_pixels(codes: dict, corners, barycentric, dirs, near):
    return shade(interpolate(codes, corners, barycentric), dirs, lobe_mask(near))


@partial(jax.jit, static_argnums=6)
def _shade_textured_pixels(planes, voxels, vertices, corners, barycentric, dirs, texel):
    z = surface_points(vertices, corners, barycentric)
    return shade_points(planes, voxels, z, dirs, texel)


def shade_raster(asset: BakedAsset | TexturedAsset, raster: Raster, camera: Camera) -> np.ndarray:
    """[H, W, 3] float32 image in [0, 1] of the asset's 8-bit codes or textures over one
    raster."""
    if isinstance(asset, TexturedAsset):
        return shade_textures(asset, raster, camera)
    clear = asset.clear.astype(np.float32) / 255.0
    return shade_codes(asset.codes_float(), asset.faces, asset.near, clear, raster, camera)


def shade_codes(
    codes: dict,
    faces: np.ndarray,
    near: np.ndarray,
    clear: np.ndarray,
    raster: Raster,
    camera: Camera,
) -> np.ndarray:
    """The same for per-vertex codes in [0, 1] of any precision (float32 [V, ...] arrays), the
    mesh's faces [F, 3], their near flags [F] and the clear colour [3] in [0, 1]."""
    face = raster.face_id.ravel()
    hit = face >= 0
    image = np.broadcast_to(np.asarray(clear, np.float32), (len(face), 3)).copy()
    if hit.any():
        _, dirs = camera_rays(camera)
        ids = face[hit]
        count = len(ids)
        # Padded to a power of two, so that views with other hit counts reuse the compiled step.
        size = max(1024, 1 << (count - 1).bit_length())
        rgb = _shade_pixels(
            {k: jnp.asarray(v, jnp.float32) for k, v in codes.items()},
            jnp.asarray(_pad(faces[ids].astype(np.int32), size)),
            jnp.asarray(_pad(raster.barycentric.reshape(-1, 3)[hit], size)),
            jnp.asarray(_pad(dirs.reshape(-1, 3)[hit].astype(np.float32), size)),
            jnp.asarray(_pad(near[ids], size)),
        )
        image[hit] = np.asarray(rgb)[:count]
    return image.reshape(camera.height, camera.width, 3)


def shade_textures(asset: TexturedAsset, raster: Raster, camera: Camera) -> np.ndarray:
    """[H, W, 3] float32 image in [0, 1] of a textured asset's uint8 textures over one raster."""
    clear = asset.clear.astype(np.float32) / np.float32(255.0)
    return shade_texels(
        asset.planes, asset.voxels, byte_texel, asset.vertices, asset.faces, clear, raster, camera
    )


def shade_texels(
    planes: np.ndarray,
    voxels: np.ndarray,
    texel: Callable,
    vertices: np.ndarray,
    faces: np.ndarray,
    clear: np.ndarray,
    raster: Raster,
    camera: Camera,
) -> np.ndarray:
    """The same for textures of any precision: `texel(planes)` (and voxels) are the texels in
    [0, 1] (`volume_textures.byte_texel` for uint8, the identity for float texels), the mesh's
    vertices [V, 3] and faces [F, 3], the clear colour [3] in [0, 1]."""
    face = raster.face_id.ravel()
    hit = face >= 0
    image = np.broadcast_to(np.asarray(clear, np.float32), (len(face), 3)).copy()
    if hit.any():
        _, dirs = camera_rays(camera)
        count = int(hit.sum())
        size = max(1024, 1 << (count - 1).bit_length())  # as in shade_codes
        rgb = _shade_textured_pixels(
            jnp.asarray(planes),
            jnp.asarray(voxels),
            jnp.asarray(vertices, jnp.float32),
            jnp.asarray(_pad(faces[face[hit]].astype(np.int32), size)),
            jnp.asarray(_pad(raster.barycentric.reshape(-1, 3)[hit], size)),
            jnp.asarray(_pad(dirs.reshape(-1, 3)[hit].astype(np.float32), size)),
            texel,
        )
        image[hit] = np.asarray(rgb)[:count]
    return image.reshape(camera.height, camera.width, 3)


def _pad(values: np.ndarray, size: int) -> np.ndarray:
    """`values` [N, ...] with zero rows appended up to `size` rows."""
    padding = [(0, size - len(values))] + [(0, 0)] * (values.ndim - 1)
    return np.pad(values, padding)


def render_supersampled(
    asset: BakedAsset | TexturedAsset, camera: Camera, subrays: int = 16
) -> np.ndarray:
    """[H, W, 3] the mean of `subrays` images whose pixels sample the stratified sub-pixel
    offsets of pipeline/rays.subpixel_offsets instead of the centres: the supersampled picture
    that the viewer's temporal anti-aliasing converges to (it visits the same offsets)."""
    caster = RayCaster(asset.vertices, asset.faces.astype(np.int32))
    total = np.zeros((camera.height, camera.width, 3), np.float64)
    for du, dv in subpixel_offsets(subrays):
        # Pixel centres of this camera look through (i + du, j + dv) of the original one.
        shifted = replace(camera, cx=camera.cx + 0.5 - du, cy=camera.cy + 0.5 - dv)
        total += shade_raster(asset, rasterise(caster, shifted), shifted)
    return (total / subrays).astype(np.float32)


def render_views(
    asset: BakedAsset | TexturedAsset, cameras: Iterable[Camera]
) -> Iterator[np.ndarray]:
    """The asset seen by each camera in turn ([H, W, 3] float32 in [0, 1])."""
    caster = RayCaster(asset.vertices, asset.faces.astype(np.int32))
    for camera in cameras:
        yield shade_raster(asset, rasterise(caster, camera), camera)

"""The reference renderer on BOG's textured asset: per pixel what a shader with LINEAR /
CLAMP_TO_EDGE textures computes, clear colour on misses, supersampling."""

import numpy as np
import trimesh

from pipeline.cameras import Camera, look_at
from pipeline.contraction import contract
from pipeline.rasteriser import rasterise
from pipeline.raycast import RayCaster
from pipeline.rays import camera_rays
from pipeline.reference_renderer import render_supersampled, render_views, shade_raster
from pipeline.textured_asset import TexturedAsset
from pipeline.volume_textures import CHANNELS
from tests.pipeline.test_volume_textures import reference_rgb


def asset(seed: int = 0, uniform: bool = False) -> TexturedAsset:
    """A sphere crossing the unit ball (so contraction bends part of it) with random textures;
    `uniform`: one diffuse colour everywhere and no lobe colour."""
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=1.2)
    rng = np.random.default_rng(seed)
    planes = rng.integers(0, 256, (3, 6, 6, CHANNELS), dtype=np.uint8)
    voxels = rng.integers(0, 256, (4, 4, 4, CHANNELS), dtype=np.uint8)
    if uniform:
        planes[:] = 128
        voxels[:] = [150, 90, 200] + [128] * 21
        for table in (planes, voxels):
            for lobe in range(3):
                table[..., 6 + 7 * lobe : 9 + 7 * lobe] = 0  # lobe colour code ~ 6e-6
    return TexturedAsset(
        mesh.vertices.astype(np.float32),
        mesh.faces.astype(np.uint32),
        planes,
        voxels,
        np.array([10, 20, 30], np.uint8),
    )


CAMERA = Camera(40.0, 40.0, 16, 12, 32, 24, look_at((3.0, 1.0, 0.8), (0, 0, 0)))


def test_render_matches_a_per_pixel_reference():
    textured = asset()
    raster = rasterise(RayCaster(textured.vertices, textured.faces.astype(np.int32)), CAMERA)
    image = shade_raster(textured, raster, CAMERA).reshape(-1, 3)
    hit = raster.covered.ravel()
    assert 0.2 < hit.mean() < 0.95
    corners = textured.faces[raster.face_id.ravel()[hit]]
    x = np.einsum("nk,nkc->nc", raster.barycentric.reshape(-1, 3)[hit], textured.vertices[corners])
    assert (np.linalg.norm(x, axis=1) > 1).any(), "some pixels must see contracted space"
    _, dirs = camera_rays(CAMERA)
    planes, voxels = (t.astype(np.float64) / 255 for t in (textured.planes, textured.voxels))
    want = reference_rgb(planes, voxels, contract(x), dirs.reshape(-1, 3)[hit])
    np.testing.assert_allclose(image[hit], want, atol=2e-5)
    np.testing.assert_allclose(
        image[~hit], np.broadcast_to([10 / 255, 20 / 255, 30 / 255], (np.sum(~hit), 3)), atol=1e-7
    )


def test_render_views_draws_each_camera():
    textured = asset(1)
    other = Camera(40.0, 40.0, 16, 12, 32, 24, look_at((-2.0, 2.5, -0.5), (0, 0, 0)))
    images = list(render_views(textured, [CAMERA, other]))
    caster = RayCaster(textured.vertices, textured.faces.astype(np.int32))
    for camera, image in zip([CAMERA, other], images, strict=True):
        assert image.shape == (24, 32, 3) and image.dtype == np.float32
        np.testing.assert_array_equal(
            image, shade_raster(textured, rasterise(caster, camera), camera)
        )
    assert not np.allclose(images[0], images[1])


def test_supersampled_uniform_texture_blends_only_at_the_silhouette():
    textured = asset(uniform=True)
    image = render_supersampled(textured, CAMERA, subrays=4)
    colour = 1 / (1 + np.exp(-3.0 * (2 * (3 * 128 + np.array([150, 90, 200])) / 255 - 4)))
    interior = np.all(np.abs(image - colour) < 1e-4, axis=-1)
    background = np.all(np.abs(image - textured.clear / 255) < 1e-6, axis=-1)
    assert interior.mean() > 0.2 and background.mean() > 0.05
    edge = ~(interior | background)
    assert 0 < edge.sum() < 0.3 * edge.size
    between = (image[edge] - textured.clear / 255) / (colour - textured.clear / 255)
    assert np.all((between > -1e-3) & (between < 1 + 1e-3))


def test_supersampling_with_one_subray_is_the_centre_render():
    textured = asset(2)
    (centre,) = render_views(textured, [CAMERA])
    np.testing.assert_allclose(render_supersampled(textured, CAMERA, 1), centre, atol=1e-6)

"""Fitting the triplane + voxel appearance: it learns a procedurally textured, glossy sphere from
rasterised views, and what it trains on is what the exported file draws."""

import jax
import numpy as np
import pytest
import trimesh

from pipeline import appearance_fitting as af
from pipeline import texture_fitting as tf
from pipeline import volume_textures as vt
from pipeline.cameras import Camera, look_at
from pipeline.config import AppearanceConfig
from pipeline.gltf_export import decode_glb, encode_glb
from pipeline.rasteriser import rasterise
from pipeline.raycast import RayCaster
from pipeline.reference_renderer import shade_raster
from pipeline.textured_asset import TexturedAsset

LIGHT = np.array([0.6, -0.3, 0.74]) / np.linalg.norm([0.6, -0.3, 0.74])


def sphere_scene(views: int = 8):
    """An icosphere of radius 0.7 (inside the unit ball: contraction is the identity there) and
    `views` 64 x 48 cameras around it."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.7)
    vertices, faces = mesh.vertices.astype(np.float32), mesh.faces.astype(np.int32)
    cameras = [
        Camera(
            60.0,
            60.0,
            32,
            24,
            64,
            48,
            look_at((2.5 * np.cos(a), 2.5 * np.sin(a), 0.8 * np.sin(2 * a)), (0, 0, 0)),
        )
        for a in np.linspace(0, 2 * np.pi, views, endpoint=False)
    ]
    return vertices, faces, cameras


def albedo(points: np.ndarray) -> np.ndarray:
    """A solid texture [N, 3]: smooth colour bands over the sphere."""
    x, y, z = points.T
    return np.stack(
        [
            0.5 + 0.3 * np.sin(4 * x + 1),
            0.45 + 0.3 * np.sin(3 * y - 2 * z),
            0.4 + 0.25 * np.cos(5 * z),
        ],
        axis=1,
    )


def true_colour(points: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """Albedo plus a highlight of a fixed light mirrored about the sphere's normal."""
    normal = points / np.maximum(np.linalg.norm(points, axis=1, keepdims=True), 1e-9)
    mirrored = dirs - 2 * np.sum(dirs * normal, axis=1, keepdims=True) * normal
    highlight = 0.35 * np.maximum(mirrored @ LIGHT, 0.0) ** 16
    return np.clip(albedo(points) + highlight[:, None], 0.0, 1.0)


BACKGROUND = np.array([0.2, 0.3, 0.4])


def scene_pixels(vertices, faces, cameras) -> af.Pixels:
    """Every pixel of every view, coloured by `true_colour` at its surface point."""
    caster = RayCaster(vertices, faces, threads=1)
    near = np.ones(len(faces), bool)
    parts = []
    for camera in cameras:
        blank = np.zeros((camera.height, camera.width, 3), np.float32)
        parts.append(af.view_pixels(rasterise(caster, camera), camera, blank, faces, near))
    pixels = af.concatenate(parts)
    points = np.einsum("nk,nkc->nc", pixels.barycentric, vertices[pixels.corners])
    rgb = np.where(
        pixels.hit[:, None], true_colour(points, pixels.dirs), BACKGROUND.astype(np.float32)
    )
    fields = {k: getattr(pixels, k) for k in af.Pixels.__annotations__}
    return af.Pixels(**{**fields, "rgb": rgb.astype(np.float32)})


def psnr(params: dict, data: dict) -> float:
    rgb = np.asarray(jax.jit(tf.render_params)(params, data))
    return float(-10 * np.log10(np.mean((rgb - np.asarray(data["rgb"])) ** 2)))


@pytest.fixture(scope="module")
def scene():
    vertices, faces, cameras = sphere_scene()
    pixels = scene_pixels(vertices, faces, cameras)
    return vertices, faces, cameras, pixels


CONFIG = AppearanceConfig(
    triplane_resolution=32,
    voxel_resolution=16,
    steps=200,
    batch_pixels=4096,
    lr_init=5e-2,
    lr_final=5e-3,
    weight_decay=0.0,
    log_every=100,
)


def test_fitting_learns_the_textured_sphere(scene):
    vertices, faces, cameras, pixels = scene
    data = tf.pixel_data(pixels, vertices)
    grey = vt.init_params(32, 16, vertices, np.full((len(vertices), 3), 0.5), BACKGROUND)
    # The stage starts from the field's colour at the vertices; here the true albedo.
    initial = vt.init_params(32, 16, vertices, albedo(vertices), BACKGROUND)
    result = tf.fit_textures(pixels, vertices, initial, CONFIG)
    start, fitted = psnr(initial, data), psnr(result.params, data)
    assert start > psnr(grey, data) + 8, "the vertex colours are a better start than grey"
    assert fitted > start + 12 and fitted > 42, (start, fitted)
    assert [h.step for h in result.history] == [100, 200]
    assert all(value.dtype == np.float32 for value in result.params.values())


def test_training_renders_what_the_decoded_glb_draws(scene):
    vertices, faces, cameras, _ = scene
    rng = np.random.default_rng(0)
    params = vt.init_params(32, 16, vertices, albedo(vertices), BACKGROUND)
    params = {k: v + rng.normal(0, 1.0, v.shape).astype(np.float32) for k, v in params.items()}
    codes = tf.to_uint8(params)
    asset = TexturedAsset(
        vertices, faces.astype(np.uint32), codes["planes"], codes["voxels"], codes["clear"]
    )
    decoded = decode_glb(encode_glb(asset))
    camera = cameras[1]
    raster = rasterise(RayCaster(vertices, faces, threads=1), camera)
    blank = np.zeros((camera.height, camera.width, 3), np.float32)
    view = af.view_pixels(raster, camera, blank, faces, np.ones(len(faces), bool))
    trained = np.asarray(jax.jit(tf.render_params)(params, tf.pixel_data(view, vertices)))
    drawn = shade_raster(decoded, raster, camera).reshape(-1, 3)
    assert raster.covered.mean() > 0.2
    np.testing.assert_allclose(trained, drawn, rtol=0, atol=1e-5)


def test_gradients_are_finite_and_touch_only_the_batch(scene):
    vertices, _, _, pixels = scene
    params = vt.init_params(32, 16, vertices, albedo(vertices), np.full(3, 0.5))
    data = tf.pixel_data(pixels, vertices)
    hit = np.flatnonzero(pixels.hit)[:50]
    batch = {k: v[hit] for k, v in data.items()}
    grads = jax.jit(jax.grad(lambda p: tf.loss_fn(p, batch)[0]))(params)
    assert all(np.isfinite(np.asarray(g)).all() for g in grads.values())
    assert not np.asarray(grads["clear"]).any(), "no pixel of the batch misses"
    touched = np.abs(np.asarray(grads["voxels"])).sum(-1) > 0
    assert 0 < touched.sum() <= 8 * len(hit)


def test_to_uint8_rounds_the_texels_the_loop_renders():
    rng = np.random.default_rng(1)
    params = {
        "planes": rng.normal(0, 3, (3, 4, 4, 24)).astype(np.float32),
        "voxels": rng.normal(0, 3, (2, 2, 2, 24)).astype(np.float32),
        "clear": rng.normal(0, 3, 3).astype(np.float32),
    }
    codes = tf.to_uint8(params)
    for key, value in params.items():
        assert codes[key].dtype == np.uint8 and codes[key].shape == value.shape
        texels = np.asarray(jax.jit(vt.logit_texel)(value))
        np.testing.assert_array_equal(np.round(texels * 255).astype(np.uint8), codes[key])

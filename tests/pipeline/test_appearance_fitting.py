import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from pipeline import appearance_fitting as af
from pipeline.cameras import Camera, look_at
from pipeline.config import AppearanceConfig
from pipeline.rasteriser import rasterise
from pipeline.raycast import RayCaster
from pipeline.reference_renderer import shade_codes
from pipeline.spherical_gaussians import near_faces


def test_quantise_rounds_forward_and_passes_gradients_through():
    u = jnp.asarray([0.0, 0.1234, 0.5, 0.9999])
    assert np.allclose(np.asarray(af.quantise(u)) * 255, np.round(np.asarray(u) * 255))
    weights = jnp.asarray([1.0, 2.0, 3.0, 4.0])
    grad = jax.grad(lambda x: jnp.sum(af.quantise(x) * weights))(u)
    assert np.allclose(np.asarray(grad), np.asarray(weights))


def test_exported_bytes_are_exactly_what_training_renders():
    rng = np.random.default_rng(0)
    params = {"diffuse": rng.normal(size=(50, 3)).astype(np.float32) * 3}
    exported = af.to_uint8(params)["diffuse"]
    rendered = np.asarray(af.codes(params)["diffuse"])
    assert np.array_equal(np.round(rendered * 255.0).astype(np.uint8), exported)
    assert np.allclose(exported / 255.0, rendered, rtol=0, atol=1e-7)  # XLA's x / 255: 1 ulp


def test_robust_loss_is_quadratic_near_zero_and_logarithmic_far():
    x = jnp.asarray([0.0, 0.01, 10.0])
    loss = np.asarray(af.robust_loss(x))
    assert loss[0] == 0.0
    assert loss[1] == pytest.approx(0.5 * (0.01 / 0.2) ** 2, rel=1e-2)
    assert loss[2] == pytest.approx(np.log(0.5 * 50**2 + 1))


def _scene(views: int = 8):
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


def _true_params(vertices: np.ndarray, specular: bool) -> dict:
    """A smooth diffuse pattern and (optionally) one strong lobe facing +x."""
    rng = np.random.default_rng(1)
    diffuse = 0.5 + 0.3 * np.sin(3 * vertices)
    params = af.init_params(len(vertices), diffuse, np.array([0.2, 0.3, 0.4]), seed=3)
    if specular:
        mean = np.zeros((len(vertices), 3, 3), np.float32) + [1.0, 0.0, 0.0]
        params["mean"] = af._logit((mean + 1) / 2)
        params["colour"][:, 0] = af._logit(np.full((len(vertices), 3), 0.4))
        params["sharpness"][:, 0] = af._logit(np.full(len(vertices), 0.35))
    params["diffuse"] += rng.normal(0, 0.01, params["diffuse"].shape).astype(np.float32)
    return params


def _pixels(vertices, faces, cameras, params) -> af.Pixels:
    """Every pixel of every view, its rgb rendered from `params` (the ground truth)."""
    near = near_faces(vertices, faces)
    caster = RayCaster(vertices, faces, threads=1)
    parts = []
    for camera in cameras:
        blank = np.zeros((camera.height, camera.width, 3), np.float32)
        parts.append(af.view_pixels(rasterise(caster, camera), camera, blank, faces, near))
    pixels = af.concatenate(parts)
    batch = {k: jnp.asarray(getattr(pixels, k)) for k in af.Pixels.__annotations__}
    rgb = np.asarray(af.render_params(params, batch))
    return af.Pixels(**{**{k: getattr(pixels, k) for k in af.Pixels.__annotations__}, "rgb": rgb})


@pytest.mark.parametrize("specular", [False, True])
def test_fitting_recovers_a_rendered_appearance(specular):
    vertices, faces, cameras = _scene()
    truth = _true_params(vertices, specular)
    pixels = _pixels(vertices, faces, cameras, truth)
    grey = np.full((len(vertices), 3), 0.5)
    initial = af.init_params(len(vertices), grey, np.array([0.5, 0.5, 0.5]))
    config = AppearanceConfig(
        steps=400, batch_pixels=4096, lr_init=3e-2, lr_final=1e-3, weight_decay=0.0, log_every=100
    )
    result = af.fit_appearance(pixels, initial, config)
    batch = {k: jnp.asarray(getattr(pixels, k)) for k in af.Pixels.__annotations__}
    fitted = np.asarray(af.render_params(result.params, batch))
    psnr = -10 * np.log10(np.mean((fitted - pixels.rgb) ** 2))
    start = -10 * np.log10(
        np.mean((np.asarray(af.render_params(initial, batch)) - pixels.rgb) ** 2)
    )
    assert psnr > start + 10 and psnr > (30 if specular else 35), (start, psnr)
    assert [h.step for h in result.history] == [100, 200, 300, 400]


def test_training_renders_what_the_reference_renderer_draws_from_the_codes():
    vertices, faces, cameras = _scene(views=1)
    params = _true_params(vertices, specular=True)
    camera, near = cameras[0], near_faces(vertices, faces)
    raster = rasterise(RayCaster(vertices, faces, threads=1), camera)
    blank = np.zeros((camera.height, camera.width, 3), np.float32)
    pixels = af.view_pixels(raster, camera, blank, faces, near)
    batch = {k: jnp.asarray(getattr(pixels, k)) for k in af.Pixels.__annotations__}
    trained = np.asarray(af.render_params(params, batch)).reshape(blank.shape)
    codes = {key: np.asarray(value) for key, value in af.codes(params).items()}
    clear = codes.pop("clear")
    drawn = shade_codes(codes, faces, near, clear, raster, camera)
    assert raster.covered.mean() > 0.2
    assert np.allclose(trained, drawn, atol=1e-6)

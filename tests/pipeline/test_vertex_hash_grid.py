"""The hash-grid parameterisation of the per-vertex appearance: it learns the textured glossy
sphere from rasterised views, it starts from the field's vertex colours, and the per-vertex
bytes it exports are the codes training rendered."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pipeline import appearance_fitting as af
from pipeline import vertex_hash_grid as vh
from pipeline.config import AppearanceConfig, ConfigError, HashGridConfig, apply_overrides, preset
from pipeline.field_training import grid_spec
from tests.pipeline.test_texture_fitting import BACKGROUND, albedo, scene_pixels, sphere_scene

CONFIG = AppearanceConfig(
    parameterisation="hash_grid",
    hash_grid=HashGridConfig(levels=6, log2_table_size=14, features=2, max_resolution=128),
    hash_hidden=32,
    hash_init_steps=200,
    steps=300,
    batch_pixels=4096,
    lr_init=1e-2,
    lr_final=1e-3,
    weight_decay=0.0,
    log_every=100,
)


@pytest.fixture(scope="module")
def scene():
    vertices, faces, cameras = sphere_scene()
    pixels = scene_pixels(vertices, faces, cameras)
    return vertices, faces, pixels


@pytest.fixture(scope="module")
def fitted(scene):
    vertices, _, pixels = scene
    return vh.fit_hash_grid(pixels, vertices, albedo(vertices), BACKGROUND, CONFIG)


def _psnr(per_vertex_logits: dict, pixels: af.Pixels) -> float:
    batch = {k: jnp.asarray(getattr(pixels, k)) for k in af.Pixels.__annotations__}
    rgb = np.asarray(jax.jit(af.render_params)(per_vertex_logits, batch))
    return float(-10 * np.log10(np.mean((rgb - pixels.rgb) ** 2)))


def test_logits_split_into_model_a_layout():
    out = jnp.arange(2 * vh.OUTPUTS, dtype=jnp.float32).reshape(2, vh.OUTPUTS)
    parts = vh.split_logits(out)
    assert {k: v.shape for k, v in parts.items()} == {
        "diffuse": (2, 3), "mean": (2, 3, 3), "colour": (2, 3, 3), "sharpness": (2, 3)
    }  # fmt: skip
    flat = np.concatenate([np.asarray(parts[k]).reshape(2, -1) for k in vh.SHAPES], axis=1)
    assert np.array_equal(flat, np.asarray(out))


def test_the_start_is_the_fields_vertex_colours(scene):
    vertices, _, _ = scene
    spec = grid_spec(CONFIG.hash_grid)
    points = vh.grid_points(vertices)
    target = albedo(vertices)
    params = vh.init_params(jax.random.PRNGKey(0), spec, CONFIG.hash_hidden, target, BACKGROUND)
    before = np.asarray(jax.nn.sigmoid(vh.vertex_logits(params, points, spec)["diffuse"]))
    params = vh.fit_initial_diffuse(params, points, target, CONFIG, spec)
    after = np.asarray(jax.nn.sigmoid(vh.vertex_logits(params, points, spec)["diffuse"]))
    error_before = np.sqrt(np.mean((before - target) ** 2))
    error_after = np.sqrt(np.mean((after - target) ** 2))
    assert error_after < 0.02 < error_before / 3, (error_before, error_after)


def test_fitting_learns_the_textured_sphere(scene, fitted):
    vertices, _, pixels = scene
    result, _ = fitted
    assert set(result.params) == {"diffuse", "mean", "colour", "sharpness", "clear"}
    assert result.params["mean"].shape == (len(vertices), 3, 3)
    grey = af.init_params(len(vertices), np.full((len(vertices), 3), 0.5), BACKGROUND)
    start = _psnr(grey, pixels)
    fitted_psnr = _psnr(result.params, pixels)
    assert fitted_psnr > start + 12 and fitted_psnr > 35, (start, fitted_psnr)
    assert [h.step for h in result.history] == [100, 200, 300]


def test_the_trained_state_does_not_grow_with_the_mesh(scene, fitted):
    vertices, _, _ = scene
    _, trained = fitted
    spec = grid_spec(CONFIG.hash_grid)
    size = sum(np.size(leaf) for leaf in jax.tree_util.tree_leaves(trained))
    expected = sum(spec.table_sizes) * spec.features
    expected += (spec.levels * spec.features + 1) * CONFIG.hash_hidden
    expected += (CONFIG.hash_hidden + 1) * vh.OUTPUTS + 3
    assert size == expected


def test_exported_bytes_are_the_codes_training_renders(scene, fitted):
    """The loop quantises the logits of a batch's vertices; export quantises those of the whole
    mesh, evaluated in other shapes: a code may differ by one step from float rounding, rarely."""
    vertices, faces, _ = scene
    result, trained = fitted
    spec = grid_spec(CONFIG.hash_grid)
    points = vh.grid_points(vertices)
    some = np.unique(faces[:40].ravel())  # a batch-sized set of vertices, as a step sees them
    in_loop = af.codes(vh.vertex_logits(trained, points[some], spec))
    exported = af.to_uint8(result.params)
    for key in af.KEYS:
        trained_bytes = np.round(np.asarray(in_loop[key]) * 255.0).astype(int)
        difference = np.abs(trained_bytes - exported[key][some].astype(int))
        assert difference.max() <= 1 and (difference == 0).mean() > 0.99, key


def test_hash_grid_is_refused_for_the_triplane_model():
    with pytest.raises(ConfigError, match="appearance.model=vertex"):
        apply_overrides(
            preset("tiny"), {"method": "bog", "appearance": {"parameterisation": "hash_grid"}}
        )
    config = apply_overrides(
        preset("tiny"),
        {"method": "bog", "appearance": {"parameterisation": "hash_grid", "model": "vertex"}},
    )
    assert config.appearance_model() == "vertex"

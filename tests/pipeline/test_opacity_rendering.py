"""Rendering the opacity grid: compositing against a Python loop over the voxels a ray meets,
opacities constant per voxel, frozen proposals receive no gradient."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.contraction import contract, uncontract
from pipeline.density_field import DensityFieldSpec, density_and_features, init_density_field
from pipeline.density_rendering import DensitySpecs
from pipeline.hash_encoding import HashGridSpec
from pipeline.opacity_field import (
    OpacityFieldSpec,
    init_opacity_field,
    voxel_length,
    voxel_opacity,
)
from pipeline.opacity_grid import GridOpacity
from pipeline.opacity_rendering import (
    UNDECIDED,
    OpacitySpecs,
    proposal_intervals,
    render_opacity_rays,
)
from pipeline.sdf_rendering import RenderSpec
from pipeline.view_colour import view_colour
from pipeline.voxel_traversal import traverse_intervals, voxel_centre, voxel_size

GRID = HashGridSpec(levels=3, log2_table_size=10, features=2, min_resolution=4, max_resolution=32)
BACKGROUND = (0.2, 0.5, 0.9)


@pytest.fixture(scope="module")
def scene():
    proposal = DensityFieldSpec(GRID, hidden=16, depth=1, colour=False)
    field = DensityFieldSpec(GRID, hidden=16, depth=1, bottleneck=4, colour_hidden=8)
    specs = OpacitySpecs(
        OpacityFieldSpec(field, resolution=32),
        DensitySpecs(field, (proposal,), RenderSpec(0.1, 4.0, (16,), 8, BACKGROUND)),
        intervals=8,
        voxels_per_interval=4,
    )
    k1, k2 = jax.random.split(jax.random.PRNGKey(0))
    params = init_opacity_field(k1, specs.field)
    # Large random tables and a large output layer give opacities spread over (0, 1).
    params["grid"] = jax.random.uniform(k2, params["grid"].shape, minval=-3.0, maxval=3.0)
    last = params["density"][-1]
    last["w"] = last["w"] * 3000.0  # the output layer starts near zero: scale it up
    frozen = {"proposals": [init_density_field(jax.random.PRNGKey(1), proposal)]}
    rng = np.random.default_rng(0)
    origins = rng.normal(size=(24, 3)) * 0.2 + np.array([0.0, -2.0, 0.0])
    dirs = rng.normal(size=(24, 3)) * 0.2 + np.array([0.0, 1.0, 0.0])
    dirs /= np.linalg.norm(dirs, axis=-1, keepdims=True)
    return specs, params, frozen, jnp.asarray(origins, jnp.float32), jnp.asarray(dirs, jnp.float32)


def test_compositing_matches_a_loop_over_the_voxels(scene):
    specs, params, frozen, origins, dirs = scene
    out = render_opacity_rays(params, frozen, specs, origins, dirs)
    t = proposal_intervals(frozen, specs, origins, dirs)
    z = contract(origins[:, None] + t[..., None] * dirs[:, None], xp=jnp)
    traversal = traverse_intervals(z, t, specs.field.resolution, specs.voxels_per_interval)
    # Every voxel's values straight from the field (one batched call), composited in a loop.
    all_alpha, feature = voxel_opacity(params, specs.field, traversal.voxel)
    all_rgb = view_colour(
        params["colour"],
        feature,
        jnp.broadcast_to(dirs[:, None], (*all_alpha.shape, 3)),
        specs.field.density.sh_degree,
    )
    all_alpha, all_rgb = np.asarray(all_alpha), np.asarray(all_rgb)
    alphas = []
    for ray in range(origins.shape[0]):
        colour, transmittance, undecided, faint, surface = np.zeros(3), 1.0, 0.0, 0.0, np.inf
        edges = np.asarray(traversal.t_edges[ray])
        for k in np.flatnonzero(np.asarray(traversal.valid[ray])):
            alpha, rgb = float(all_alpha[ray, k]), all_rgb[ray, k]
            alphas.append(alpha)
            colour += transmittance * alpha * rgb
            if UNDECIDED[0] < alpha < UNDECIDED[1]:
                undecided += transmittance * alpha
            if alpha <= UNDECIDED[0]:
                faint += transmittance * alpha
            if alpha > 0.5 and surface == np.inf:
                surface = 0.5 * (edges[k] + edges[k + 1])
            transmittance *= 1.0 - alpha
        colour += transmittance * np.asarray(BACKGROUND)
        np.testing.assert_allclose(np.asarray(out["rgb"][ray]), colour, atol=2e-5)
        np.testing.assert_allclose(float(out["acc"][ray]), 1 - transmittance, atol=2e-5)
        np.testing.assert_allclose(float(out["undecided"][ray]), undecided, atol=2e-5)
        np.testing.assert_allclose(float(out["faint"][ray]), faint, atol=2e-5)
        np.testing.assert_allclose(float(out["surface"][ray]), surface, rtol=1e-5)
    # The scene is a real test: opacities both near 0, near 1 and in between.
    alphas = np.array(alphas)
    assert (alphas < 0.05).any() and (alphas > 0.95).any()
    assert ((alphas > 0.2) & (alphas < 0.8)).any()


def test_opacity_is_constant_inside_a_voxel(scene):
    specs, params, _, _, _ = scene
    h = 4.0 / specs.field.resolution
    voxel = jnp.array([[3, 17, 20], [16, 16, 16]])
    alpha, feature = voxel_opacity(params, specs.field, voxel)
    # The same voxels reached from points anywhere inside them.
    rng = np.random.default_rng(1)
    for _ in range(5):
        z = -2.0 + (np.asarray(voxel) + rng.uniform(0.01, 0.99, (2, 3))) * h
        index = jnp.floor((jnp.asarray(z) + 2.0) / h).astype(jnp.int32)
        again, _ = voxel_opacity(params, specs.field, index)
        np.testing.assert_array_equal(np.asarray(again), np.asarray(alpha))


def test_frozen_proposals_get_no_gradient_and_the_grid_does(scene):
    specs, params, frozen, origins, dirs = scene

    def loss(p, f):
        return jnp.mean(render_opacity_rays(p, f, specs, origins, dirs)["rgb"])

    grad_params, grad_frozen = jax.grad(loss, argnums=(0, 1))(params, frozen)
    assert all(not np.any(np.asarray(g)) for g in jax.tree_util.tree_leaves(grad_frozen))
    assert np.any(np.asarray(grad_params["grid"]))
    assert all(np.all(np.isfinite(np.asarray(g))) for g in jax.tree_util.tree_leaves(grad_params))


def test_compacted_segments_render_and_differentiate_as_every_segment(scene):
    specs, params, frozen, origins, dirs = scene
    t = proposal_intervals(frozen, specs, origins, dirs)
    z = contract(origins[:, None] + t[..., None] * dirs[:, None], xp=jnp)
    share = float(traverse_intervals(z, t, specs.field.resolution, 4).valid.mean())
    assert share < 0.9  # the scene leaves segments to skip

    def render(budget):
        compact = dataclasses.replace(specs, segment_budget=budget)
        return render_opacity_rays(params, frozen, compact, origins, dirs)

    def loss(p, budget):
        compact = dataclasses.replace(specs, segment_budget=budget)
        out = render_opacity_rays(p, frozen, compact, origins, dirs)
        return jnp.mean(out["rgb"] ** 2) + jnp.mean(out["alpha"])

    dense, compact = render(1.0), render(share + 0.02)
    assert float(compact["dropped"]) == 0.0
    for name in ("rgb", "depth", "acc", "undecided", "faint", "weights", "alpha", "valid"):
        np.testing.assert_allclose(np.asarray(compact[name]), np.asarray(dense[name]), atol=1e-6)
    grads = [jax.grad(loss)(params, budget) for budget in (1.0, share + 0.02)]
    for a, b in zip(*(jax.tree_util.tree_leaves(g) for g in grads), strict=True):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)
    # Too few slots: the batch's last valid segments are dropped, and the share says how many.
    short = render(share / 2)
    np.testing.assert_allclose(float(short["dropped"]), 0.5, atol=0.01)
    assert np.asarray(short["valid"]).sum() < np.asarray(dense["valid"]).sum()


def test_voxel_length_is_the_cube_root_of_the_voxels_metric_volume():
    """Against the inverse contraction's Jacobian: a contracted voxel of edge h covers
    |det J| h^3 of metric volume, inside the unit ball and out."""
    h = voxel_size(64)
    rng = np.random.default_rng(2)
    directions = rng.normal(size=(40, 3))
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    radii = rng.uniform(0.1, 1.95, size=(40, 1))
    z = jnp.asarray(directions * radii, jnp.float32)
    jacobians = jax.vmap(jax.jacfwd(lambda p: uncontract(p, xp=jnp)))(z)
    expected = h * np.abs(np.linalg.det(np.asarray(jacobians, np.float64))) ** (1.0 / 3.0)
    np.testing.assert_allclose(np.asarray(voxel_length(z, 64)), expected, rtol=1e-3)
    inside = radii[:, 0] <= 1.0
    np.testing.assert_allclose(np.asarray(voxel_length(z, 64))[inside], h, rtol=1e-6)


def test_a_voxels_alpha_is_its_density_over_its_length(scene):
    specs, params, _, _, _ = scene
    voxel = jnp.array([[3, 17, 20], [16, 16, 16], [31, 2, 0]])
    alpha, _ = voxel_opacity(params, specs.field, voxel)
    z = voxel_centre(voxel, specs.field.resolution)
    sigma, _ = density_and_features(params, specs.field.density, z)
    length = voxel_length(z, specs.field.resolution)
    np.testing.assert_allclose(
        np.asarray(alpha), 1 - np.exp(-np.asarray(sigma * length)), rtol=1e-5
    )
    doubled = dataclasses.replace(specs.field, gain=2.0)
    again, _ = voxel_opacity(params, doubled, voxel)
    np.testing.assert_allclose(1 - np.asarray(again), (1 - np.asarray(alpha)) ** 2, rtol=1e-5)


def test_the_grid_as_a_function_of_voxels_is_voxel_opacity_in_chunks(scene):
    specs, params, _, _, _ = scene
    voxels = np.random.default_rng(2).integers(0, specs.field.resolution, (1000, 3))
    alpha = GridOpacity(params, specs.field, chunk=256)(voxels)  # 3 full chunks and a padded one
    expected, _ = voxel_opacity(params, specs.field, jnp.asarray(voxels))
    assert alpha.shape == (1000,) and alpha.dtype == np.float32
    np.testing.assert_allclose(alpha, np.asarray(expected), rtol=1e-5, atol=1e-7)

"""BakedSDF's field: VolSDF density, beta schedule, reflection, geometric initialisation."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
from scipy.stats import laplace

from pipeline.hash_encoding import HashGridSpec
from pipeline.sdf_field import (
    SdfFieldSpec,
    annealed_beta,
    init_sdf_field,
    laplace_density,
    reflect,
    sdf_and_features,
    sdf_with_gradient,
)

SPEC = SdfFieldSpec(HashGridSpec(levels=4, log2_table_size=12, features=2, max_resolution=64))


def test_laplace_density_matches_scipy():
    f = np.linspace(-1.0, 1.0, 201)
    for beta in (0.1, 0.01):
        expected = laplace.cdf(-f, scale=beta) / beta
        np.testing.assert_allclose(
            laplace_density(jnp.asarray(f), beta), expected, rtol=1e-5, atol=1e-30
        )


def test_density_is_finite_with_finite_gradients_for_extreme_sdf():
    f = jnp.array([-1e6, -10.0, 0.0, 10.0, 1e6])
    grad = jax.vmap(jax.grad(lambda x: laplace_density(x, 1e-3)))(f)
    assert jnp.all(jnp.isfinite(laplace_density(f, 1e-3))) and jnp.all(jnp.isfinite(grad))
    assert laplace_density(jnp.array(0.0), 0.1) == 5.0  # half of 1/beta on the surface


def test_beta_schedule_endpoints_and_monotone():
    t = jnp.linspace(0, 1, 50)
    betas = annealed_beta(t, 0.1, 0.001)
    np.testing.assert_allclose([betas[0], betas[-1]], [0.1, 0.001], rtol=1e-6)
    assert jnp.all(jnp.diff(betas) < 0)


def test_reflection_keeps_angle_to_normal():
    key1, key2 = jax.random.split(jax.random.PRNGKey(0))
    n = jax.random.normal(key1, (100, 3))
    n /= jnp.linalg.norm(n, axis=-1, keepdims=True)
    d = jax.random.normal(key2, (100, 3))
    d /= jnp.linalg.norm(d, axis=-1, keepdims=True)
    r = reflect(d, n)
    np.testing.assert_allclose(jnp.linalg.norm(r, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(jnp.sum(r * n, -1), -jnp.sum(d * n, -1), atol=1e-5)


def test_field_starts_as_a_sphere_with_unit_gradient():
    params = init_sdf_field(jax.random.PRNGKey(0), SPEC)
    z = jax.random.uniform(jax.random.PRNGKey(1), (500, 3), minval=-1.5, maxval=1.5)
    f, feat, grad = sdf_with_gradient(params, SPEC, z)
    np.testing.assert_allclose(f, jnp.linalg.norm(z, axis=-1) - SPEC.sphere_radius, atol=0.02)
    np.testing.assert_allclose(jnp.linalg.norm(grad, axis=-1), 1.0, atol=0.05)
    assert feat.shape == (500, SPEC.bottleneck)
    f_only, _ = sdf_and_features(params, SPEC, z)
    np.testing.assert_allclose(f_only, f, rtol=1e-6)


def test_unbounded_field_starts_as_ball_and_far_dome():
    spec = SdfFieldSpec(SPEC.grid, sphere_radius=0.5, shell_radius=1.9)
    params = init_sdf_field(jax.random.PRNGKey(0), spec)
    z = jax.random.uniform(jax.random.PRNGKey(2), (500, 3), minval=-1.15, maxval=1.15)
    radius = jnp.linalg.norm(z, axis=-1)
    f, _ = sdf_and_features(params, spec, z)
    np.testing.assert_allclose(f, jnp.minimum(radius - 0.5, 1.9 - radius), atol=0.02)
    assert jnp.all(f[radius > 1.9] < 0) and jnp.all(f[(radius > 0.6) & (radius < 1.8)] > 0)


def test_gradient_matches_autodiff_after_training_like_perturbation():
    """The chain-rule gradient equals reverse-mode autodiff of f, with non-trivial tables."""
    spec = SdfFieldSpec(SPEC.grid, shell_radius=1.9)
    params = init_sdf_field(jax.random.PRNGKey(4), spec)
    noise = jax.random.normal(jax.random.PRNGKey(5), params["grid"].shape) * 0.05
    params = {**params, "grid": params["grid"] + noise}
    params["sdf"][-1]["w"] = params["sdf"][-1]["w"] * 300.0
    z = jax.random.uniform(jax.random.PRNGKey(6), (300, 3), minval=-1.9, maxval=1.9)
    f, feat, grad = sdf_with_gradient(params, spec, z)
    autodiff = jax.grad(lambda zz: jnp.sum(sdf_and_features(params, spec, zz)[0]))(z)
    np.testing.assert_allclose(grad, autodiff, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(f, sdf_and_features(params, spec, z)[0], rtol=1e-5, atol=1e-6)
    assert float(jnp.max(jnp.abs(grad - grad.mean(0)))) > 0.1  # the grid term is not negligible


def test_a_pull_on_one_region_leaves_a_distant_one_alone():
    """Adam steps that lower f near one point barely move f across the field: the SDF MLP has
    no bias, a parameter that would shift f everywhere at Adam's full step size (on an
    unbounded scene that closed the far dome in on the cameras)."""
    spec = SdfFieldSpec(SPEC.grid, shell_radius=1.9)
    params = init_sdf_field(jax.random.PRNGKey(0), spec)
    near = jnp.array([1.0, 0.0, 0.0]) + 0.05 * jax.random.normal(jax.random.PRNGKey(1), (64, 3))
    far = jnp.array([-1.0, 0.0, 0.0]) + 0.05 * jax.random.normal(jax.random.PRNGKey(2), (64, 3))
    optimizer = optax.adam(1e-2, b1=0.9, b2=0.99, eps=1e-15)  # as the field's training
    state = optimizer.init(params)

    def loss(p):
        return jnp.mean(sdf_and_features(p, spec, near)[0])

    @jax.jit
    def step(p, s):
        updates, s = optimizer.update(jax.grad(loss)(p), s, p)
        return optax.apply_updates(p, updates), s

    before = sdf_and_features(params, spec, far)[0]
    for _ in range(30):
        params, state = step(params, state)
    assert float(loss(params)) < float(jnp.mean(jnp.linalg.norm(near, axis=-1) - 0.5)) - 0.2
    moved = jnp.abs(sdf_and_features(params, spec, far)[0] - before)
    assert float(jnp.max(moved)) < 0.02

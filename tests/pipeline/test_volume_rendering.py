"""Volume-rendering quadrature: weights against loop references, opaque bins, compositing."""

import jax
import jax.numpy as jnp
import numpy as np

from pipeline import volume_rendering

# The tests call jitted versions: that checks every function traces, and one compilation per
# shape is far cheaper than compiling each primitive as eager mode does.
alpha_weights_from_alphas = jax.jit(volume_rendering.alpha_weights_from_alphas)
composite = jax.jit(volume_rendering.composite)
compute_alpha_weights = jax.jit(volume_rendering.compute_alpha_weights)


def random_rays(seed, num_rays=64, num_bins=32):
    rng = np.random.default_rng(seed)
    tdist = np.sort(rng.uniform(0.0, 5.0, size=(num_rays, num_bins + 1)), axis=-1)
    density = rng.exponential(2.0, size=(num_rays, num_bins)) * (rng.random((num_rays, 1)) < 0.9)
    return density.astype(np.float32), tdist.astype(np.float32)


def brute_force_density_weights(density, tdist):
    weights = np.zeros(density.shape)
    for r in range(density.shape[0]):
        trans = 1.0
        for i in range(density.shape[1]):
            alpha = 1.0 - np.exp(-float(density[r, i]) * (float(tdist[r, i + 1]) - tdist[r, i]))
            weights[r, i] = trans * alpha
            trans *= 1.0 - alpha
    return weights


def brute_force_alpha_weights(alpha):
    weights = np.zeros(alpha.shape)
    for r in range(alpha.shape[0]):
        for k in range(alpha.shape[1]):
            weights[r, k] = alpha[r, k] * np.prod([1.0 - alpha[r, j] for j in range(k)])
    return weights


def test_alpha_weights_match_python_loop():
    density, tdist = random_rays(0)
    np.testing.assert_allclose(
        compute_alpha_weights(density, tdist),
        brute_force_density_weights(density, tdist),
        rtol=1e-5,
        atol=1e-6,
    )


def test_weights_sum_to_one_minus_exp_total_optical_depth():
    density, tdist = random_rays(1)
    total_depth = np.sum(density.astype(np.float64) * np.diff(tdist.astype(np.float64)), axis=-1)
    np.testing.assert_allclose(
        jnp.sum(compute_alpha_weights(density, tdist), axis=-1),
        1.0 - np.exp(-total_depth),
        rtol=1e-5,
        atol=1e-6,
    )


def test_dirs_norm_scales_the_step():
    density, tdist = random_rays(2)
    norm = np.random.default_rng(3).uniform(0.5, 2.0, size=(density.shape[0], 1))
    np.testing.assert_allclose(
        compute_alpha_weights(density, tdist, dirs_norm=norm),
        brute_force_density_weights(density * norm, tdist),
        rtol=1e-5,
        atol=1e-6,
    )


def test_huge_density_puts_all_weight_in_one_bin():
    tdist = jnp.linspace(1.0, 3.0, 11)[None].repeat(10, axis=0)
    density = jnp.full((10, 10), 1e-4).at[jnp.arange(10), jnp.arange(10)].set(1e8)
    weights = compute_alpha_weights(density, tdist)
    np.testing.assert_allclose(jnp.diagonal(weights), 1.0, atol=1e-3)
    assert np.all(np.asarray(weights)[np.triu_indices(10, k=1)] == 0.0)
    grad = jax.jit(jax.grad(lambda d: jnp.sum(compute_alpha_weights(d, tdist) * tdist[..., 1:])))(
        density
    )
    assert jnp.all(jnp.isfinite(grad))


def test_alphas_weights_match_python_loop():
    alpha = np.random.default_rng(4).uniform(0.0, 1.0, size=(32, 16)) ** 3
    np.testing.assert_allclose(
        alpha_weights_from_alphas(jnp.asarray(alpha, jnp.float32)),
        brute_force_alpha_weights(alpha),
        rtol=1e-5,
        atol=1e-6,
    )


def test_density_and_alpha_paths_agree():
    density, tdist = random_rays(5)
    alpha = 1.0 - jnp.exp(-density * jnp.diff(tdist, axis=-1))
    np.testing.assert_allclose(
        alpha_weights_from_alphas(alpha), compute_alpha_weights(density, tdist), atol=1e-5
    )


def test_opaque_alpha_zeroes_later_weights_with_finite_gradients():
    num_bins, k = 8, 3
    alpha = jnp.asarray(np.random.default_rng(6).uniform(0.1, 0.9, num_bins), jnp.float32)
    alpha = alpha.at[k].set(1.0)
    weights = alpha_weights_from_alphas(alpha)
    assert np.all(np.asarray(weights[k + 1 :]) == 0.0)
    np.testing.assert_allclose(jnp.sum(weights), 1.0, rtol=1e-6)

    # d w_m / d alpha_j, brute force: w_m = alpha_m prod_{i<m} (1 - alpha_i).
    a = np.asarray(alpha, np.float64)
    expected = np.zeros((num_bins, num_bins))
    for m in range(num_bins):
        for j in range(m + 1):
            others = np.prod([1.0 - a[i] for i in range(m) if i != j])
            expected[m, j] = others if j == m else -a[m] * others
    jac = jax.jit(jax.jacrev(alpha_weights_from_alphas))(alpha)
    assert jnp.all(jnp.isfinite(jac))
    np.testing.assert_allclose(jac, expected, atol=1e-6)


def brute_force_composite(weights, rgb, tdist, background):
    color = np.zeros((weights.shape[0], 3))
    depth = np.zeros(weights.shape[0])
    for r in range(weights.shape[0]):
        acc = 0.0
        for i in range(weights.shape[1]):
            color[r] += weights[r, i] * rgb[r, i]
            depth[r] += weights[r, i] * 0.5 * (tdist[r, i] + tdist[r, i + 1])
            acc += weights[r, i]
        color[r] += (1.0 - acc) * background
        depth[r] = depth[r] / acc if acc > 0 else tdist[r, -1]
    return color, depth


def test_composite_matches_brute_force():
    density, tdist = random_rays(7)
    rgb = np.random.default_rng(8).uniform(size=density.shape + (3,)).astype(np.float32)
    background = np.array([1.0, 0.5, 0.25], np.float32)
    weights = compute_alpha_weights(density, tdist)
    out = composite(weights, rgb, tdist, background)
    color, depth = brute_force_composite(np.asarray(weights), rgb, tdist, background)
    np.testing.assert_allclose(out.rgb, color, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(out.depth, depth, rtol=1e-5)
    np.testing.assert_allclose(out.acc, jnp.sum(weights, axis=-1), rtol=1e-6)


def test_composite_background_and_depth_limits():
    tdist = jnp.linspace(2.0, 6.0, 5)
    rgb = jnp.full((4, 3), 0.3)
    empty = composite(jnp.zeros(4), rgb, tdist, background=1.0)
    np.testing.assert_allclose(empty.rgb, 1.0)
    assert empty.acc == 0.0 and empty.depth == 6.0
    opaque = composite(alpha_weights_from_alphas(jnp.array([0.0, 1.0, 0.5, 0.5])), rgb, tdist, 1.0)
    np.testing.assert_allclose(opaque.rgb, 0.3)
    np.testing.assert_allclose(opaque.depth, 3.5)


def test_jit_and_gradients_are_finite():
    density, tdist = random_rays(9, num_rays=8)
    density[0] = 0.0
    density[1, 4] = 1e9
    rgb = jnp.full(density.shape + (3,), 0.5)

    def loss(density, tdist, alpha):
        color_d, depth_d, _ = composite(compute_alpha_weights(density, tdist), rgb, tdist, 1.0)
        color_a, depth_a, _ = composite(alpha_weights_from_alphas(alpha), rgb, tdist, 1.0)
        return jnp.sum(color_d + color_a) + jnp.sum(depth_d + depth_a)

    alpha = jnp.asarray(np.random.default_rng(10).uniform(size=density.shape), jnp.float32)
    alpha = alpha.at[:, 5].set(1.0).at[0].set(0.0)
    grads = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(density, tdist, alpha)
    assert all(jnp.all(jnp.isfinite(g)) for g in grads)

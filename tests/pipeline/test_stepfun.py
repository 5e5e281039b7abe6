"""Step functions: sampling against the brute-force inverse CDF, resampling, proposal losses."""

import jax
import jax.numpy as jnp
import numpy as np

from pipeline import stepfun

# The tests call jitted versions: that checks every function traces, and one compilation per
# shape is far cheaper than compiling each primitive as eager mode does.
antialiased_interlevel_loss = jax.jit(stepfun.antialiased_interlevel_loss)
blur_and_resample_weights = jax.jit(stepfun.blur_and_resample_weights)
blur_stepfun = jax.jit(stepfun.blur_stepfun)
integrate_weights = jax.jit(stepfun.integrate_weights)
interlevel_loss = jax.jit(stepfun.interlevel_loss)
lossfun_outer = jax.jit(stepfun.lossfun_outer)
outer = jax.jit(stepfun.outer)
resample = jax.jit(stepfun.resample)
sample = jax.jit(
    stepfun.sample, static_argnames=("num_samples", "single_jitter", "deterministic_center")
)
sample_intervals = jax.jit(stepfun.sample_intervals, static_argnames=("num_samples",))


def random_histograms(seed, num_rays=16, num_bins=12, zero_fraction=0.3):
    """Sorted endpoints on [0, 10] and weights summing to < 1, some bins exactly empty."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 10.0, size=(num_rays, num_bins + 1)), axis=-1)
    w = rng.uniform(size=(num_rays, num_bins)) * (rng.random((num_rays, num_bins)) > zero_fraction)
    w[:, 0] += 1e-2  # every ray keeps some mass
    w *= rng.uniform(0.5, 1.0, size=(num_rays, 1)) / w.sum(axis=-1, keepdims=True)
    return t.astype(np.float32), w.astype(np.float32)


def brute_force_inverse_cdf(u, t, w):
    w = w / w.sum()
    cdf = np.concatenate([[0.0], np.cumsum(w)])
    out = np.empty(len(u))
    for s, q in enumerate(u):
        j = max(i for i in range(len(w)) if cdf[i] <= q and w[i] > 0)
        out[s] = t[j] + (q - cdf[j]) / w[j] * (t[j + 1] - t[j])
    return out


def brute_force_resample(t_new, t, w):
    out = np.zeros(len(t_new) - 1)
    for i in range(len(out)):
        for j in range(len(w)):
            overlap = min(t_new[i + 1], t[j + 1]) - max(t_new[i], t[j])
            if overlap > 0:
                out[i] += w[j] * overlap / (t[j + 1] - t[j])
    return out


def brute_force_outer(t, t_env, w_env):
    out = np.zeros(len(t) - 1)
    for i in range(len(out)):
        for j in range(len(w_env)):
            if t_env[j] < t[i + 1] and t_env[j + 1] > t[i]:
                out[i] += w_env[j]
    return out


def test_integrate_weights_is_a_padded_cdf():
    _, w = random_histograms(0)
    w[:, -3:] = 0.0  # empty bins at the far end must stay exactly at 1
    cw = np.asarray(integrate_weights(jnp.asarray(w)))
    assert np.all(cw[:, 0] == 0.0) and np.all(cw[:, -4:] == 1.0)
    assert np.all(np.diff(cw, axis=-1) >= 0.0)
    expected = np.cumsum(w, axis=-1) / w.sum(axis=-1, keepdims=True)
    np.testing.assert_allclose(cw[:, 1:], expected, atol=1e-6)
    np.testing.assert_allclose(integrate_weights(jnp.zeros(4)), [0.0, 0.25, 0.5, 0.75, 1.0])


def test_deterministic_samples_match_brute_force_inverse_cdf():
    t, w = random_histograms(1)
    for center in (True, False):
        samples = np.asarray(sample(None, t, w, 9, deterministic_center=center))
        u = (np.arange(9) + 0.5) / 9 if center else np.linspace(0.0, 1.0 - 1.2e-7, 9)
        for r in range(len(t)):
            expected = brute_force_inverse_cdf(u, t[r].astype(np.float64), w[r].astype(np.float64))
            np.testing.assert_allclose(samples[r], expected, atol=2e-4)


def test_stochastic_samples_follow_the_histogram():
    t, w = random_histograms(2, num_rays=1)
    num_rays, num_samples = 500, 16
    tb, wb = np.repeat(t, num_rays, axis=0), np.repeat(w, num_rays, axis=0)
    expected = w[0] / w[0].sum() * num_rays * num_samples
    for single_jitter in (False, True):
        samples = sample(jax.random.PRNGKey(0), tb, wb, num_samples, single_jitter=single_jitter)
        counts, _ = np.histogram(np.asarray(samples), bins=t[0])
        assert np.all(counts[expected == 0] == 0)
        full = expected > 0
        chi2 = np.sum((counts[full] - expected[full]) ** 2 / expected[full])
        # Multinomial draws give chi2 ~ degrees of freedom (< 30 with near certainty here);
        # stratified draws are more even still.
        assert chi2 < 30.0, (single_jitter, chi2)


def test_samples_are_sorted_stratified_and_inside_the_histogram():
    t, w = random_histograms(3)
    samples = np.asarray(sample(jax.random.PRNGKey(1), t, w, 32))
    assert np.all(np.diff(samples, axis=-1) >= 0.0)
    assert np.all(samples >= t[:, :1]) and np.all(samples <= t[:, -1:])
    # Sample i sits at a quantile inside stratum [i/32, (i+1)/32] of the brute-force CDF.
    for r in range(len(t)):
        cdf = np.concatenate([[0.0], np.cumsum(w[r] / w[r].sum())])
        quantile = np.interp(samples[r], t[r], cdf)
        strata = np.arange(32)
        assert np.all((quantile >= strata / 32 - 1e-5) & (quantile <= (strata + 1) / 32 + 1e-5))


def test_empty_ray_samples_every_bin_equally():
    t = jnp.array([0.0, 1.0, 3.0, 4.0])
    samples = sample(None, t, jnp.zeros(3), 6, deterministic_center=True)
    np.testing.assert_allclose(samples, [0.25, 0.75, 1.5, 2.5, 3.25, 3.75], atol=1e-6)


def test_sample_intervals_match_brute_force_and_are_sorted_inside_domain():
    t, w = random_histograms(4)
    centers = np.asarray(sample(None, t, w, 8, deterministic_center=True), np.float64)
    mid = 0.5 * (centers[:, 1:] + centers[:, :-1])
    ends = [2 * centers[:, :1] - mid[:, :1], mid, 2 * centers[:, -1:] - mid[:, -1:]]
    expected = np.clip(np.concatenate(ends, axis=-1), t[:, :1], t[:, -1:])
    np.testing.assert_allclose(sample_intervals(None, t, w, 8), expected, atol=1e-5)

    domain = (2.0, 8.0)
    intervals = np.asarray(sample_intervals(jax.random.PRNGKey(2), t, w, 64, domain=domain))
    assert intervals.shape == (len(t), 65)
    assert np.all(np.diff(intervals, axis=-1) >= 0.0)
    assert np.all(intervals >= domain[0]) and np.all(intervals <= domain[1])


def test_resample_matches_brute_force():
    t, w = random_histograms(5)
    t_new = np.sort(np.random.default_rng(6).uniform(-1.0, 11.0, size=(len(t), 20)), axis=-1)
    got = np.asarray(resample(t_new, t, w))
    for r in range(len(t)):
        np.testing.assert_allclose(got[r], brute_force_resample(t_new[r], t[r], w[r]), atol=1e-6)


def test_outer_matches_brute_force_and_bounds_the_mass():
    t_env, w_env = random_histograms(7)
    t = np.sort(np.random.default_rng(8).uniform(-1.0, 11.0, size=(len(t_env), 30)), axis=-1)
    t[:, 5] = t_env[:, 3]  # shared endpoints: touching bins must not count
    t = np.sort(t, axis=-1)
    got = np.asarray(outer(t, t_env, w_env))
    for r in range(len(t)):
        np.testing.assert_allclose(got[r], brute_force_outer(t[r], t_env[r], w_env[r]), atol=1e-6)
    assert np.all(got >= np.asarray(resample(t, t_env, w_env)) - 1e-6)
    np.testing.assert_array_equal(outer(t_env, t_env, w_env), w_env)


def test_interlevel_loss_matches_brute_force():
    t, w = random_histograms(9, num_bins=24)
    t_prop, w_prop = random_histograms(10)
    bound = np.stack([brute_force_outer(*args) for args in zip(t, t_prop, w_prop, strict=True)])
    eps = np.finfo(np.float32).eps
    expected = np.mean(np.maximum(0.0, w - bound) ** 2 / (w + eps))
    np.testing.assert_allclose(interlevel_loss(t, w, [t_prop], [w_prop]), expected, rtol=1e-5)
    per_bin = lossfun_outer(t, w, t_prop, w_prop)
    np.testing.assert_allclose(jnp.mean(per_bin), expected, rtol=1e-5)


def test_interlevel_loss_is_zero_when_the_proposal_bounds_the_final_histogram():
    t_prop, w_prop = random_histograms(11)
    assert interlevel_loss(t_prop, w_prop, [t_prop], [w_prop]) == 0.0
    # A finer final histogram holding at most the proposal's mass in every bin.
    t = np.sort(np.random.default_rng(12).uniform(0.0, 10.0, size=(len(t_prop), 40)), axis=-1)
    scale = np.random.default_rng(13).uniform(0.0, 1.0, size=(len(t), 39))
    w = np.asarray(resample(t, t_prop, w_prop)) * scale
    loss = interlevel_loss(t, w, [t_prop, t_prop], [w_prop, w_prop])
    assert loss == 0.0


def test_interlevel_loss_is_positive_when_the_proposal_misses_mass():
    t = jnp.linspace(0.0, 1.0, 11)
    w_final = jnp.zeros(10).at[7].set(0.9)
    w_prop = jnp.zeros(10).at[2].set(0.9)
    assert interlevel_loss(t, w_final, [t], [w_prop]) > 0.0
    half = jnp.zeros(10).at[7].set(0.45)
    np.testing.assert_allclose(
        interlevel_loss(t, w_final, [t], [half]), 0.45**2 / (0.9 + 1.2e-7) / 10, rtol=1e-5
    )


def test_interlevel_loss_trains_only_the_proposal():
    t, w = random_histograms(14, num_bins=24)
    t_prop, w_prop = random_histograms(15)
    grad_w, grad_t, grad_wp = jax.jit(
        jax.grad(
            lambda w, t, wp: stepfun.interlevel_loss(t, w, [t_prop, t_prop], [wp, 0.5 * wp]),
            argnums=(0, 1, 2),
        )
    )(w, t, w_prop)
    assert np.all(np.asarray(grad_w) == 0.0) and np.all(np.asarray(grad_t) == 0.0)
    assert jnp.all(jnp.isfinite(grad_wp)) and jnp.any(grad_wp != 0.0)
    # More proposal mass never hurts (up to the rounding of running sums in the gradient).
    assert np.all(np.asarray(grad_wp) <= 1e-6 * np.max(np.abs(grad_wp)))


def test_blurred_density_matches_brute_force():
    t, w = random_histograms(16)
    radius = 0.3
    knots, values = blur_stepfun(t, w, radius)
    x = np.random.default_rng(17).uniform(-1.0, 11.0, size=(len(t), 200))
    for r in range(len(t)):
        cw = np.concatenate([[0.0], np.cumsum(w[r].astype(np.float64))])
        mean_density = (np.interp(x[r] + radius, t[r], cw) - np.interp(x[r] - radius, t[r], cw)) / (
            2 * radius
        )
        spline = np.interp(x[r], knots[r], values[r], left=0.0, right=0.0)
        np.testing.assert_allclose(spline, mean_density, atol=2e-5)


def test_blur_and_resample_matches_quadrature_and_keeps_the_mass():
    t, w = random_histograms(18, num_rays=4)
    radius = 0.25
    t_new = np.sort(np.random.default_rng(19).uniform(-1.0, 11.0, size=(len(t), 15)), axis=-1)
    got = np.asarray(blur_and_resample_weights(t_new, t, w, radius))
    for r in range(len(t)):
        cw = np.concatenate([[0.0], np.cumsum(w[r].astype(np.float64))])
        for i in range(t_new.shape[1] - 1):
            x = np.linspace(t_new[r, i], t_new[r, i + 1], 2001)
            density = (np.interp(x + radius, t[r], cw) - np.interp(x - radius, t[r], cw)) / (
                2 * radius
            )
            quadrature = np.sum(0.5 * (density[1:] + density[:-1]) * np.diff(x))  # trapezoid rule
            np.testing.assert_allclose(got[r, i], quadrature, atol=1e-4)
    cover = np.stack([t[:, 0] - radius, t[:, -1] + radius], axis=-1)
    mass = blur_and_resample_weights(cover, t, w, radius)[:, 0]
    np.testing.assert_allclose(mass, w.sum(-1), rtol=1e-6)


def test_antialiased_interlevel_loss_trains_only_the_proposal():
    t, w = random_histograms(20, num_bins=24)
    t_prop, w_prop = random_histograms(21, num_bins=24)
    grads = jax.jit(
        jax.grad(
            lambda w, t, wp, tp: stepfun.antialiased_interlevel_loss(t, w, [tp], [wp], [0.1]),
            argnums=(0, 1, 2, 3),
        )
    )(w, t, w_prop, t_prop)
    assert np.all(np.asarray(grads[0]) == 0.0) and np.all(np.asarray(grads[1]) == 0.0)
    assert jnp.any(grads[2] != 0.0)
    # Unlike `outer`, the blurred proposal moves smoothly with its endpoints.
    assert all(jnp.all(jnp.isfinite(g)) for g in grads) and jnp.any(grads[3] != 0.0)
    # For a proposal equal to the final histogram, the blur alone costs: about linearly in the
    # radius, and far less than a wrong proposal.
    equal = [antialiased_interlevel_loss(t, w, [t], [w], [r]) for r in (1e-1, 1e-2, 1e-3)]
    assert equal[0] > equal[1] > equal[2] > 0.0
    wrong = antialiased_interlevel_loss(t, w, [t_prop], [w_prop], [1e-3])
    assert equal[2] < 1e-2 * wrong


def test_gradients_are_finite():
    t, w = random_histograms(22)

    def loss(t, w, key):
        t_next = stepfun.sample_intervals(key, t, w, 16)
        return jnp.sum(stepfun.resample(t_next, t, w) * t_next[..., 1:])

    grad = jax.jit(jax.grad(loss, argnums=(0, 1)))
    grads = grad(t, w, jax.random.PRNGKey(3))
    assert all(jnp.all(jnp.isfinite(g)) for g in grads) and jnp.any(grads[0] != 0.0)
    # An empty ray falls back to equal bins; its gradients are finite too.
    grads = grad(t, np.zeros_like(w), jax.random.PRNGKey(3))
    assert all(jnp.all(jnp.isfinite(g)) for g in grads)

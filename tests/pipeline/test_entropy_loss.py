"""BOG's entropy loss: its values, the direction it pushes opacities, and its schedule."""

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.entropy_loss import binary_entropy, entropy_loss, entropy_weight


def test_binary_entropy_values_in_bits():
    p = np.array([0.5, 0.25, 0.75, 0.1, 0.0, 1.0])
    expected = [1.0, 0.8112781, 0.8112781, 0.4689956, 0.0, 0.0]
    np.testing.assert_allclose(np.asarray(binary_entropy(jnp.asarray(p))), expected, atol=3e-5)


def test_entropy_matches_the_formula_on_random_opacities():
    p = np.random.default_rng(0).uniform(0.001, 0.999, 1000)
    reference = -p * np.log2(p) - (1 - p) * np.log2(1 - p)
    np.testing.assert_allclose(np.asarray(binary_entropy(jnp.asarray(p))), reference, atol=1e-6)


def test_descent_pulls_opacities_below_a_half_to_zero_and_above_to_one():
    p = jnp.array([0.1, 0.4, 0.6, 0.9])
    grad = np.asarray(jax.grad(lambda q: jnp.sum(binary_entropy(q)))(p))
    assert grad[0] > 0 and grad[1] > 0 and grad[2] < 0 and grad[3] < 0
    # and stays finite at exactly binary values
    assert np.all(
        np.isfinite(np.asarray(jax.grad(lambda q: entropy_loss(q))(jnp.array([0.0, 1.0]))))
    )


def test_loss_is_the_mean_over_masked_samples():
    alpha = jnp.array([[0.5, 0.25, 0.0], [0.5, 0.9, 0.3]])
    mask = jnp.array([[True, True, False], [False, False, False]])
    np.testing.assert_allclose(float(entropy_loss(alpha, mask)), (1.0 + 0.8112781) / 2, rtol=1e-5)
    np.testing.assert_allclose(
        float(entropy_loss(alpha)), float(np.mean(np.asarray(binary_entropy(alpha)))), rtol=1e-6
    )


def test_schedule_waits_then_ramps_linearly_then_holds():
    progress = jnp.array([0.0, 0.1, 0.2, 0.25, 0.4, 0.7, 1.0])
    got = np.asarray(entropy_weight(progress, 0.5, 0.1, 0.3))
    np.testing.assert_allclose(got, [0.0, 0.0, 0.5 / 3, 0.25, 0.5, 0.5, 0.5], atol=1e-6)
    step = np.asarray(entropy_weight(progress, 0.5, 0.2, 0.0))
    np.testing.assert_allclose(step, [0.0, 0.0, 0.5, 0.5, 0.5, 0.5, 0.5])

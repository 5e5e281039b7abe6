"""Proposal-weight annealing: uniform sampling at the start, the proposal's own at the end."""

import jax.numpy as jnp
import numpy as np

from pipeline.sdf_rendering import RESAMPLE_PADDING, proposal_anneal, resampling_weights


def test_anneal_runs_from_zero_to_one_monotonically():
    t = jnp.linspace(0.0, 1.0, 101)
    a = np.asarray(proposal_anneal(t))
    assert a[0] == 0.0 and abs(a[-1] - 1.0) < 1e-6 and np.all(np.diff(a) > 0)


def test_resampling_weights_flatten_with_anneal():
    s = jnp.array([[0.0, 0.1, 0.1, 0.5, 1.0]])  # one zero-width bin
    w = jnp.array([[0.7, 0.0, 0.2, 0.1]])
    flat = np.asarray(resampling_weights(w, s, 0.0))[0]
    np.testing.assert_allclose(flat, [1 / 3, 0.0, 1 / 3, 1 / 3], atol=1e-6)
    own = np.asarray(resampling_weights(w, s, 1.0))[0]
    np.testing.assert_allclose(own, [0.7, 0.0, 0.2, 0.1], atol=1e-3)
    half = np.asarray(resampling_weights(w, s, 0.5))[0]
    expected = np.sqrt(np.array([0.7, 0.0, 0.2, 0.1]) + RESAMPLE_PADDING) * [1, 0, 1, 1]
    np.testing.assert_allclose(half, expected / expected.sum(), atol=1e-6)


def test_tiny_weights_do_not_steer_sampling():
    """Weights far below the padding (rounding noise) give the same resampling weights."""
    s = jnp.linspace(0.0, 1.0, 5)[None]
    a = resampling_weights(jnp.array([[0.5, 1e-12, 1e-9, 0.5]]), s, 0.1)
    b = resampling_weights(jnp.array([[0.5, 1e-9, 1e-12, 0.5]]), s, 0.1)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-6)

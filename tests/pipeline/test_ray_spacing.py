"""Normalised ray distance: s_to_t inverts t_to_s and maps [0, 1] onto [near, far]."""

import jax.numpy as jnp
import numpy as np

from pipeline.ray_spacing import s_to_t, t_to_s


def test_endpoints_and_inverse():
    near, far = 0.05, 1000.0
    s = jnp.linspace(0.0, 1.0, 101)
    t = s_to_t(s, near, far)
    np.testing.assert_allclose([t[0], t[-1]], [near, far], rtol=1e-4)
    assert jnp.all(jnp.diff(t) > 0)
    np.testing.assert_allclose(t_to_s(t, near, far), s, atol=1e-5)


def test_linear_near_and_contracted_far():
    near, far = 0.1, 100.0
    s = jnp.linspace(0.0, 1.0, 1001)
    t = np.asarray(s_to_t(s, near, far))
    inside = t < 0.99
    steps = np.diff(t)[inside[:-1]]
    np.testing.assert_allclose(steps, steps[0], rtol=1e-3)  # evenly spaced within t < 1
    far_part = t > 1.01
    g = 2 - 1 / t[far_part]
    np.testing.assert_allclose(np.diff(g), np.diff(g)[0], rtol=1e-2)  # even in 2 - 1/t beyond

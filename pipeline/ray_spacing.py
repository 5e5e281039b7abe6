"""Normalised ray distance s in [0, 1] and metric distance t, mip-NeRF 360 style.

`s` is linear in `g(t)`, with `g(t) = t` for t < 1 and `2 - 1/t` beyond: the radial profile of
scene contraction, so evenly spaced s put evenly spaced samples near the camera and samples
evenly spaced in contracted space far away. Proposal histograms live in s; densities are
integrated over t. `near` and `far` are metric distances along unit-direction rays.
"""

from __future__ import annotations

import jax.numpy as jnp


def _g(t):
    return jnp.where(t < 1.0, t, 2.0 - 1.0 / jnp.maximum(t, 1.0))


def _g_inverse(u):
    return jnp.where(u < 1.0, u, 1.0 / jnp.maximum(2.0 - u, 1e-6))


def s_to_t(s, near: float, far: float):
    """Metric distances of normalised distances s in [0, 1]."""
    g_near, g_far = _g(jnp.asarray(near)), _g(jnp.asarray(far))
    return _g_inverse(g_near + s * (g_far - g_near))


def t_to_s(t, near: float, far: float):
    """Normalised distances of metric distances t in [near, far]."""
    g_near, g_far = _g(jnp.asarray(near)), _g(jnp.asarray(far))
    return (_g(t) - g_near) / (g_far - g_near)

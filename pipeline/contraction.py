"""Scene contraction of mip-NeRF 360 and its inverse.

`contract(x) = x` for |x| <= 1, else `(2 - 1/|x|) x/|x|`: all of R^3 maps into the open ball of
radius 2, the unit ball unchanged. Grids live in contracted space [-2, 2]^3; `uncontract` maps
mesh vertices back to the (normalised) world.

Both are written so that values and gradients are finite everywhere, the origin and the unit
sphere included: the norm is never differentiated at 0 (inside the ball the identity branch is
taken, and the other branch's norm is clamped away from 0). `xp` is numpy or jax.numpy.
"""

from __future__ import annotations

import numpy as np

# Inverse contraction is singular at |z| = 2 (infinity); points are kept just inside.
MAX_CONTRACTED_RADIUS = 2.0 - 1e-6


def contract(x, xp=np):
    """[..., 3] world points to contracted points, |result| < 2."""
    mag_sq = xp.maximum(1.0, xp.sum(x * x, axis=-1, keepdims=True))
    mag = xp.sqrt(mag_sq)
    # For |x| <= 1 the clamp makes the scale (2 mag - 1) / mag^2 equal to 1: the identity branch.
    return x * ((2.0 * mag - 1.0) / mag_sq)


def uncontract(z, xp=np):
    """[..., 3] contracted points (|z| < 2) to world points; the inverse of `contract`.

    Points at or beyond radius 2 are first pulled to just inside it.
    """
    mag = xp.sqrt(xp.maximum(1.0, xp.sum(z * z, axis=-1, keepdims=True)))
    clamped = xp.minimum(mag, MAX_CONTRACTED_RADIUS)
    # |x| = 1 / (2 - |z|) outside the ball; the direction is kept. Identity where mag == 1.
    return z / ((2.0 - clamped) * mag)

"""BOG's entropy loss, which makes opacities binary, and its warm-up schedule.

`H(p) = -p log2 p - (1 - p) log2 (1 - p)` (methods.md, "Binary Opacity Grids 2"): 1 bit at
p = 1/2, 0 at p = 0 and p = 1; its gradient pushes p below 1/2 towards 0 and above towards 1.
`L_ent = mean_k H(alpha_k)` over the voxels the rays composite.

The schedule: no entropy loss for the first `start` fraction of training (geometry first forms
from the photometric loss alone: binarising opacities before the surfaces are where the photos
put them freezes them where they happen to be), then a linear ramp over `ramp` to the full
weight, kept to the end.
"""

from __future__ import annotations

import jax.numpy as jnp

# H is evaluated on [EPS, 1 - EPS]: its derivative log2((1 - p) / p) is infinite at 0 and 1.
EPS = 1e-6


def binary_entropy(p):
    """[...] H(p) in bits of probabilities p [...] in [0, 1]."""
    p = jnp.clip(p, EPS, 1.0 - EPS)
    return -(p * jnp.log2(p) + (1.0 - p) * jnp.log2(1.0 - p))


def entropy_loss(alpha, mask=None):
    """Scalar mean of H(alpha) over the entries where `mask` (default: all)."""
    h = binary_entropy(alpha)
    if mask is None:
        return jnp.mean(h)
    mask = mask.astype(h.dtype)
    return jnp.sum(h * mask) / jnp.maximum(jnp.sum(mask), 1.0)


def entropy_weight(progress, weight: float, start: float, ramp: float):
    """The entropy loss's weight at training fraction `progress`: 0 until `start`, rising
    linearly to `weight` at `start + ramp`, then constant."""
    if ramp <= 0:
        return jnp.where(progress >= start, weight, 0.0)
    return weight * jnp.clip((progress - start) / ramp, 0.0, 1.0)

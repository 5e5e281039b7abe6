"""Volume-rendering quadrature: weights from densities or opacities, and compositing.

Terms, as in `pipeline.stepfun`:

- `tdist` [..., n+1]: sorted bin endpoints along each ray, in units of the ray direction's
  length (metric distances for Kiln's unit-direction rays).
- `density` [..., n]: the density sigma in each bin (finite, >= 0), per unit length.
- `alpha` [..., n]: a bin's opacity in [0, 1].
- `weights` [..., n]: the fraction of the ray's light that each bin contributes; their sum is
  the accumulated opacity `acc` <= 1, and `1 - acc` of the background shows through.

NeRF-style fields (Zip-NeRF, BakedSDF) give densities:
`w_i = T_i (1 - exp(-sigma_i delta_i))`, `T_i = exp(-sum_{j<i} sigma_j delta_j)`.
Binary Opacity Grids composites opacities directly: `w_k = alpha_k prod_{j<k} (1 - alpha_j)`.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


def compute_alpha_weights(density, tdist, dirs_norm=1.0):
    """[..., n] weights `T_i (1 - exp(-sigma_i delta_i))` of densities [..., n] over tdist.

    `dirs_norm` (a scalar or [..., 1]) is |d| when tdist is measured in multiples of a non-unit
    direction d, so that `delta_i` is a length. The transmittance is exp of minus a running sum
    of optical depths, started at 0, rather than a product of (1 - alpha): T_0 is exactly 1, no
    log of a vanishing 1 - alpha is taken, and an opaque bin drives later T to 0 smoothly.
    """
    optical_depth = density * jnp.diff(tdist, axis=-1) * dirs_norm
    # expm1 keeps 1 - exp(-x) accurate for the tiny optical depths of empty space.
    alpha = -jnp.expm1(-optical_depth)
    depth_before = jnp.cumsum(optical_depth[..., :-1], axis=-1)
    zero = jnp.zeros_like(optical_depth[..., :1])
    trans = jnp.exp(-jnp.concatenate([zero, depth_before], axis=-1))
    return alpha * trans


def alpha_weights_from_alphas(alpha):
    """[..., n] weights `alpha_k prod_{j<k} (1 - alpha_j)` of opacities alpha [..., n] in [0, 1].

    The product is a cumulative product, not exp(cumsum(log1p(-alpha))): BOG's binarised
    opacities reach alpha = 1 exactly, which in log form is log(0) = -inf and NaN gradients
    (or, clamped below 1, a transmittance that never quite reaches 0). With the cumulative
    product an opaque bin zeroes every later weight exactly, and the gradient (products of the
    other factors, no division) stays finite.
    """
    trans = jnp.cumprod(1.0 - alpha[..., :-1], axis=-1)
    one = jnp.ones_like(alpha[..., :1])
    return alpha * jnp.concatenate([one, trans], axis=-1)


class Composited(NamedTuple):
    """What `composite` returns."""

    rgb: jax.Array  # [..., 3] colour, background included
    depth: jax.Array  # [...] expected distance where the ray ends, given that it ends in the volume
    acc: jax.Array  # [...] accumulated opacity, sum of the weights


def composite(weights, rgb, tdist, background=0.0) -> Composited:
    """Composite colours rgb [..., n, 3] with weights [..., n] over tdist [..., n+1].

    `background` (a scalar, [3] or [..., 3]: NeRF-synthetic's white, or one learned clear colour)
    shows through with weight `1 - acc`. `depth` is the weighted mean of the bin midpoints,
    normalised by `acc` so that it does not shrink towards 0 on faint rays, clamped to
    [t_0, t_n]; a ray with `acc == 0` gets the far end `t_n`.
    """
    acc = jnp.sum(weights, axis=-1)
    color = jnp.sum(weights[..., None] * rgb, axis=-2) + (1.0 - acc[..., None]) * background
    t_mid = 0.5 * (tdist[..., 1:] + tdist[..., :-1])
    hit = acc > 0
    # The inner where keeps the gradient of the unused branch finite where acc == 0.
    depth = jnp.sum(weights * t_mid, axis=-1) / jnp.where(hit, acc, 1.0)
    depth = jnp.where(hit, depth, tdist[..., -1])
    return Composited(color, jnp.clip(depth, tdist[..., 0], tdist[..., -1]), acc)

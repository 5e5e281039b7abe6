"""mip-NeRF 360's distortion loss: the weight along a ray pulled into one compact interval.

`L_dist(s, w) = sum_{i,j} w_i w_j |m_i - m_j| + 1/3 sum_i w_i^2 (s_{i+1} - s_i)`, with `s`
[..., n+1] bin edges in normalised distance and `m` the bin midpoints (mip-NeRF 360, eq. 15).
It is small when the weights sit in one short bin (a surface) and large when they spread
along the ray (fog). Zip-NeRF keeps it; BOG trains with Zip-NeRF's losses, and for an opacity
grid it is what turns a shell of faint voxels into one opaque voxel: the entropy loss alone
only pulls every faint voxel further towards 0, and no single voxel crosses 1/2 on its own.
The double sum is computed in O(n) from running sums: `2 sum_i w_i sum_{j<i} w_j (m_i - m_j)`.
"""

from __future__ import annotations

import jax.numpy as jnp


def distortion_loss(s, w):
    """[...] the distortion of weights w [..., n] over bin edges s [..., n+1]."""
    mid = 0.5 * (s[..., 1:] + s[..., :-1])
    w_before = jnp.cumsum(w, axis=-1) - w
    wm_before = jnp.cumsum(w * mid, axis=-1) - w * mid
    inter = 2.0 * jnp.sum(w * (mid * w_before - wm_before), axis=-1)
    intra = jnp.sum(w**2 * (s[..., 1:] - s[..., :-1]), axis=-1) / 3.0
    return inter + intra

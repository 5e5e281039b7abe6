"""Proposal sampling along rays (mip-NeRF 360 / Zip-NeRF), shared by every field type.

Terms: `s` is normalised ray distance in [0, 1] (ray_spacing.py), `s_edges` [R, n+1] sorted bin
endpoints in s, `t_edges` [R, n+1] the same in metric distance along unit-direction rays.
A *level* is a function `(z [R, n, 3] contracted bin midpoints, t_edges [R, n+1]) -> weights
[R, n]`: a proposal field's volume-rendering histogram. Starting from `n_0` equal bins in s,
each level's histogram is resampled into the next level's bins; the positions are never
trained (stop-gradient), only the levels' weights are, by the interlevel loss.

BakedSDF's proposal levels are small SDFs (sdf_rendering.py), Zip-NeRF's are small density
fields (density_rendering.py); BOG reuses the converged Zip-NeRF levels, frozen, to hand its
opacity grid the intervals to traverse (opacity_rendering.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp

from pipeline import stepfun
from pipeline.contraction import contract
from pipeline.ray_spacing import s_to_t

Level = Callable[[jax.Array, jax.Array], jax.Array]

RESAMPLE_PADDING = 1e-4


def ray_points(origins, dirs, s_edges, near: float, far: float):
    """Bin midpoints in contracted space [R, n, 3] and metric bin edges [R, n+1]."""
    t_edges = s_to_t(s_edges, near, far)
    t_mid = 0.5 * (t_edges[..., 1:] + t_edges[..., :-1])
    x = origins[:, None, :] + t_mid[..., None] * dirs[:, None, :]
    return contract(x, xp=jnp), t_edges


def resampling_weights(weights, s_edges, anneal):
    """The proposal weights the next level samples from: `weights ** anneal`, normalised.

    Zip-NeRF's annealing: with `anneal` near 0 at the start of training the next level samples
    nearly uniformly in s, so surfaces the proposal has not found yet still get samples (and
    gradients); at `anneal = 1` it samples the proposal's histogram itself. Zero-width bins
    get no weight. Every bin's weight is padded by `RESAMPLE_PADDING` (mip-NeRF 360's resample
    padding) before the log: weights near 0 then all count alike, instead of their rounding
    errors (which differ with how the batch is split over devices) being amplified by the log.
    """
    logits = anneal * jnp.log(weights + RESAMPLE_PADDING)
    logits = jnp.where(s_edges[..., 1:] > s_edges[..., :-1], logits, -jnp.inf)
    return jax.nn.softmax(logits, axis=-1)


def proposal_anneal(progress, slope: float = 10.0):
    """Schlick's bias curve of the training fraction: 0 at the start, 1 at the end (Zip-NeRF)."""
    t = jnp.clip(progress, 0.0, 1.0)
    return slope * t / ((slope - 1.0) * t + 1.0)


def sample_along_proposals(
    levels: Sequence[Level],
    counts: Sequence[int],
    origins,
    dirs,
    near: float,
    far: float,
    first_bins: int,
    key=None,
    anneal=1.0,
):
    """Run the proposal levels and return the final bins and every level's histogram.

    `levels[k]` weighs the bins it is given and the next `counts[k]` bins are drawn from it;
    the first level sees `first_bins` equal bins in s. With `key=None` the resampling is
    deterministic (strata centres), with a key stratified-jittered. Returns `s_edges` [R,
    counts[-1]+1] of the final bins and the lists `s_props`, `w_props` (one histogram per
    level) for the interlevel loss.
    """
    num_rays = origins.shape[0]
    s_edges = jnp.broadcast_to(jnp.linspace(0.0, 1.0, first_bins + 1), (num_rays, first_bins + 1))
    keys = [None] * len(counts) if key is None else list(jax.random.split(key, len(counts)))
    s_props, w_props = [], []
    for level, count, level_key in zip(levels, counts, keys, strict=True):
        z, t_edges = ray_points(origins, dirs, s_edges, near, far)
        weights = level(z, t_edges)
        s_props.append(s_edges)
        w_props.append(weights)
        s_edges = jax.lax.stop_gradient(
            stepfun.sample_intervals(
                level_key,
                s_edges,
                resampling_weights(jax.lax.stop_gradient(weights), s_edges, anneal),
                count,
                domain=(0.0, 1.0),
            )
        )
    return s_edges, s_props, w_props

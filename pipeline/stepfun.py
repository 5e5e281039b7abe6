"""Step functions along rays: sampling, resampling, and the proposal (interlevel) loss.

Terms, fixed for the module (those of mip-NeRF 360 and Zip-NeRF):

- `t` [..., n+1]: sorted bin endpoints along a ray (distances, or any monotone reparameterisation
  of them such as mip-NeRF 360's normalised s-distance).
- `w` [..., n]: bin weights, non-negative and summing to at most 1: the volume-rendering weights
  of `pipeline.volume_rendering`, the mass the ray deposits in each bin.
- `p` [..., n]: densities `w / (t[..., 1:] - t[..., :-1])`; `w` is the histogram of `p`.
- `cw` [..., n+1]: cumulative sums of `w`, starting at 0.

Mass is spread uniformly within a bin, so `cw` is piecewise linear in `t`, and `sample` is exact
inverse-CDF sampling of it. Leading axes `...` are rays and broadcast; the last axis runs along
the ray. Randomness is an explicit `key`; `key=None` gives the deterministic version.

The proposal loss is mip-NeRF 360's (eq. 13-14): the proposal histogram, summed over every one of
its bins that overlaps a bin of the final (NeRF) histogram, must bound that bin's weight. The
anti-aliased variant is Zip-NeRF's: the proposal's densities are blurred by a box filter and
resampled onto the final bins before the same penalty.
"""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

import jax
import jax.numpy as jnp

EPS = float(jnp.finfo(jnp.float32).eps)

# Searches compare every query with every endpoint: the arrays along a ray are short (tens to a
# few hundred), and this compiles far faster than a binary search and suits GPUs.
_searchsorted_left = jnp.vectorize(
    partial(jnp.searchsorted, side="left", method="compare_all"), signature="(n),(m)->(m)"
)
_searchsorted_right = jnp.vectorize(
    partial(jnp.searchsorted, side="right", method="compare_all"), signature="(n),(m)->(m)"
)
_take = jnp.vectorize(lambda values, idx: values[idx], signature="(n),(m)->(m)")


def _interp(x, xp, fp):
    """[..., m] the piecewise-linear function through (xp [..., k] sorted, fp [..., k]) at x
    [..., m], constant beyond the ends: `jnp.interp` batched over the leading axes."""
    i = jnp.clip(_searchsorted_right(xp, x), 1, xp.shape[-1] - 1)
    x0, x1, f0, f1 = _take(xp, i - 1), _take(xp, i), _take(fp, i - 1), _take(fp, i)
    width = x1 - x0
    positive = width > 0
    # The inner where keeps the gradient finite across repeated knots.
    frac = jnp.clip((x - x0) / jnp.where(positive, width, 1.0), 0.0, 1.0)
    return jnp.where(positive, f0 + frac * (f1 - f0), f0)


def weight_to_pdf(t, w):
    """[..., n] densities of the histogram (t, w); a zero-width bin gets density 0."""
    width = t[..., 1:] - t[..., :-1]
    positive = width > 0
    return jnp.where(positive, w / jnp.where(positive, width, 1.0), 0.0)


def pdf_to_weight(t, p):
    """[..., n] weights of the densities p [..., n] over the bins t [..., n+1]."""
    return p * (t[..., 1:] - t[..., :-1])


def cumulative_weights(w):
    """[..., n+1] running sums of w [..., n], starting at 0 (not normalised)."""
    return jnp.concatenate([jnp.zeros_like(w[..., :1]), jnp.cumsum(w, axis=-1)], axis=-1)


def integrate_weights(w):
    """[..., n+1] the CDF of w [..., n] normalised: exactly 0 first and exactly 1 last.

    Entries after the last bin with mass are set to exactly 1 (rounding can leave the normalised
    running sums a few ulp short), so that every quantile in [0, 1) inverts to a point inside a
    bin with mass, never into empty bins at the far end. A ray with no mass at all gets the CDF
    of equal bin weights.
    """
    cw = cumulative_weights(w)
    total = cw[..., -1:]
    has_mass = total > 0
    # The inner where keeps the unused branch's gradient finite on empty rays.
    cdf = jnp.minimum(1.0, cw / jnp.where(has_mass, total, 1.0))
    # Counting the bins with mass from each entry on is exact, unlike comparing float sums.
    bins_with_mass_after = jnp.flip(jnp.cumsum(jnp.flip(w > 0, -1), axis=-1), -1)
    done = jnp.concatenate([bins_with_mass_after == 0, jnp.ones_like(total, bool)], axis=-1)
    cdf = jnp.where(done, 1.0, cdf)
    return jnp.where(has_mass, cdf, jnp.linspace(0.0, 1.0, w.shape[-1] + 1))


def invert_cdf(u, t, w):
    """[..., m] where the CDF of the histogram (t, w), normalised, reaches the quantiles u [..., m].

    To sample from logits instead of weights, pass `jax.nn.softmax(logits)`.
    """
    return _interp(u, integrate_weights(w), t)


def _quantiles(key, batch_shape, num_samples, single_jitter, deterministic_center):
    """[*batch_shape, num_samples] sorted quantiles in [0, 1)."""
    if key is None:
        if deterministic_center:
            u = (jnp.arange(num_samples) + 0.5) / num_samples
        else:
            u = jnp.linspace(0.0, 1.0, num_samples)
        return jnp.broadcast_to(jnp.minimum(u, 1.0 - EPS), batch_shape + (num_samples,))
    jitter = jax.random.uniform(key, batch_shape + ((1,) if single_jitter else (num_samples,)))
    # One draw per stratum [i/n, (i+1)/n): sorted, and covering [0, 1) evenly.
    return jnp.minimum((jnp.arange(num_samples) + jitter) / num_samples, 1.0 - EPS)


def sample(key, t, w, num_samples, single_jitter=False, deterministic_center=False):
    """[..., num_samples] sorted points drawn from the histogram (t, w) by inverse-CDF sampling.

    With a key the quantiles are stratified: one uniform draw in each of `num_samples` equal
    strata of [0, 1), the same offset along the whole ray if `single_jitter`. With `key=None`
    they are the strata centres `(i + 1/2) / num_samples` if `deterministic_center`, else evenly
    spaced from 0 to 1, both ends included; `deterministic_center` is ignored with a key.
    `w` need not sum to 1 (it is normalised); an all-zero `w` samples every bin equally.
    """
    u = _quantiles(key, t.shape[:-1], num_samples, single_jitter, deterministic_center)
    return invert_cdf(u, t, w)


def sample_intervals(key, t, w, num_samples, single_jitter=False, domain=None):
    """[..., num_samples+1] sorted endpoints of the next level's bins, drawn from (t, w).

    As in mip-NeRF 360: `num_samples` stratified points (strata centres with `key=None`) are
    drawn, bins are cut halfway between neighbouring points, the outermost endpoints mirror the
    first and last cut about the first and last point, and all endpoints are clamped to
    `domain = (t_min, t_max)` (floats or arrays [..., 1]; default the ends of `t`). Clamping is
    monotone, so the endpoints stay sorted. Gradients flow through the result; stop them in the
    caller, as mip-NeRF 360 does (sample positions are not trained).
    """
    if num_samples < 2:
        raise ValueError(f"sample_intervals needs num_samples >= 2, got {num_samples}")
    t_min, t_max = (t[..., :1], t[..., -1:]) if domain is None else domain
    centers = sample(key, t, w, num_samples, single_jitter, deterministic_center=True)
    mid = 0.5 * (centers[..., 1:] + centers[..., :-1])
    first = 2.0 * centers[..., :1] - mid[..., :1]
    last = 2.0 * centers[..., -1:] - mid[..., -1:]
    return jnp.clip(jnp.concatenate([first, mid, last], axis=-1), t_min, t_max)


def resample(t_new, t, w):
    """[..., m] the mass of the histogram (t, w) inside each bin of t_new [..., m+1].

    Mass is uniform within a bin of `t`; beyond the ends of `t` there is none.
    """
    return jnp.diff(_interp(t_new, t, cumulative_weights(w)), axis=-1)


def outer(t, t_env, w_env):
    """[..., n] for each bin of t [..., n+1], the summed weight of the overlapping bins of
    (t_env [..., m+1], w_env [..., m]): mip-NeRF 360's bound (eq. 13).

    A bin of `t_env` counts when it overlaps by a positive length, so bins that only touch at an
    endpoint do not, and `outer(t, t, w) == w` exactly. It is the most mass a bin of `t` can
    hold if the mass lies where the envelope puts it.
    """
    cw_env = cumulative_weights(w_env)
    num_env = w_env.shape[-1]
    # The first overlapping bin is the one holding t_i: one less than the endpoints <= t_i.
    lo = jnp.clip(_searchsorted_right(t_env, t[..., :-1]) - 1, 0, num_env)
    # One past the last overlapping bin: the number of endpoints < t_{i+1}.
    hi = jnp.clip(_searchsorted_left(t_env, t[..., 1:]), 0, num_env)
    # Repeated endpoints can put hi before lo; then nothing overlaps.
    summed = _take(cw_env, jnp.maximum(hi, lo)) - _take(cw_env, lo)
    # One overlapping bin (the common case, and every bin when t == t_env) is read directly:
    # a difference of running sums is off by rounding, enough to make a perfect proposal's
    # loss 1e-15 rather than 0.
    single = _take(w_env, jnp.minimum(lo, num_env - 1))
    return jnp.where(hi == lo + 1, single, summed)


def lossfun_outer(t, w, t_env, w_env, eps=EPS):
    """[..., n] mip-NeRF 360's penalty on weight in (t, w) that the envelope (t_env, w_env)
    does not cover: max(0, w - outer)^2 / (w + eps).

    Dividing by w makes a bin the envelope misses entirely cost w, not w^2: light bins count.
    """
    return jnp.maximum(0.0, w - outer(t, t_env, w_env)) ** 2 / (w + eps)


def interlevel_loss(t_final, w_final, t_props: Sequence, w_props: Sequence, eps=EPS) -> jax.Array:
    """Scalar proposal loss: sum over proposal levels of mean(lossfun_outer) (mip-NeRF 360).

    `t_final`, `w_final` [..., n+1], [..., n] are the final (NeRF) histogram; `t_props`,
    `w_props` one histogram per proposal level, each [..., m_k+1], [..., m_k].
    """
    # The proposal is supervised by the NeRF, never the reverse: the final histogram is a
    # constant here, so this loss trains only the proposal weights (mip-NeRF 360, Sec. 3: the
    # NeRF "leads" and the proposal "follows"). Without it the NeRF would also be pulled towards
    # the coarser proposal instead of only fitting the images.
    t_final = jax.lax.stop_gradient(t_final)
    w_final = jax.lax.stop_gradient(w_final)
    losses = [
        jnp.mean(lossfun_outer(t_final, w_final, tp, wp, eps))
        for tp, wp in zip(t_props, w_props, strict=True)
    ]
    return jnp.sum(jnp.stack(losses)) if losses else jnp.zeros(())


def blur_stepfun(t, w, radius):
    """The densities of (t, w) convolved with a box of half-width `radius` > 0 (Zip-NeRF).

    Returns the result as a linear spline: sorted knots [..., 2(n+1)] (every endpoint moved by
    -radius and +radius) and its values there [..., 2(n+1)], zero at both ends. The blurred
    density at x is the mean density over [x - radius, x + radius], (cw(x + r) - cw(x - r)) / 2r
    with `cw` the piecewise-linear cumulative weight; it is linear between the knots.
    """
    cw = cumulative_weights(w)
    knots = jnp.sort(jnp.concatenate([t - radius, t + radius], axis=-1), axis=-1)
    values = (_interp(knots + radius, t, cw) - _interp(knots - radius, t, cw)) / (2.0 * radius)
    return knots, values


def _integrate_linspline_1d(q, x, y):
    """[m] integral from x[0] to each q of the linear spline through (x [k], y [k])."""
    area = cumulative_weights(0.5 * (y[1:] + y[:-1]) * jnp.diff(x))
    q = jnp.clip(q, x[0], x[-1])
    k = jnp.clip(jnp.searchsorted(x, q, side="right", method="compare_all") - 1, 0, x.shape[0] - 2)
    width = x[k + 1] - x[k]
    positive = width > 0
    slope = jnp.where(positive, (y[k + 1] - y[k]) / jnp.where(positive, width, 1.0), 0.0)
    # Within a segment the area from its start is a trapezoid up to the value at q.
    return area[k] + (y[k] + 0.5 * slope * (q - x[k])) * (q - x[k])


_integrate_linspline = jnp.vectorize(_integrate_linspline_1d, signature="(m),(k),(k)->(m)")


def blur_and_resample_weights(t_new, t, w, radius):
    """[..., m] the mass of the blurred densities of (t, w) in each bin of t_new [..., m+1]."""
    knots, values = blur_stepfun(t, w, radius)
    area = _integrate_linspline(t_new, knots, values)
    # Rounding can leave an empty bin a tiny negative mass.
    return jnp.maximum(0.0, jnp.diff(area, axis=-1))


def antialiased_interlevel_loss(
    t_final, w_final, t_props: Sequence, w_props: Sequence, radii: Sequence[float], eps=EPS
) -> jax.Array:
    """Scalar Zip-NeRF proposal loss: per level, the proposal blurred by a box of half-width
    `radii[k]` and resampled onto the final bins, then max(0, w - w_blur)^2 / (w + eps), averaged.

    Shapes as in `interlevel_loss`; the final histogram is again a constant (stop-gradient), for
    the same reason. Unlike `outer`, a blurred resampling is not an upper bound: the loss of a
    proposal equal to the final histogram is small, not zero.
    """
    t_final = jax.lax.stop_gradient(t_final)
    w_final = jax.lax.stop_gradient(w_final)
    losses = [
        jnp.mean(
            jnp.maximum(0.0, w_final - blur_and_resample_weights(t_final, tp, wp, r)) ** 2
            / (w_final + eps)
        )
        for tp, wp, r in zip(t_props, w_props, radii, strict=True)
    ]
    return jnp.sum(jnp.stack(losses)) if losses else jnp.zeros(())

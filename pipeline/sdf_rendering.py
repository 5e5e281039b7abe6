"""Volume rendering of BakedSDF's field along rays, with proposal sampling.

Per ray: `len(proposal_samples)` proposal levels, each a small SDF field whose VolSDF density
(with its own beta) gives a histogram over normalised distance s (ray_spacing.py); the next
level's bins are drawn from it (stepfun.sample_intervals, positions not trained); the final level
evaluates the main field with its gradient, so it also yields normals and eikonal samples.
Shapes: origins / dirs [R, 3] (unit directions), outputs [R, ...].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline import stepfun
from pipeline.contraction import contract
from pipeline.ray_spacing import s_to_t
from pipeline.sdf_field import (
    SdfFieldSpec,
    colour_logits,
    laplace_density,
    safe_normalize,
    sdf_and_features,
    sdf_with_gradient,
)
from pipeline.volume_rendering import composite, compute_alpha_weights


@dataclass(frozen=True)
class RenderSpec:
    """Static sampling settings; `background` None means unbounded (black beyond the far end)."""

    near: float
    far: float
    proposal_samples: tuple[int, ...] = (64, 32)
    final_samples: int = 32
    background: tuple[float, float, float] | None = (1.0, 1.0, 1.0)


@dataclass(frozen=True)
class FieldSpecs:
    """The static specs of the main field and of each proposal level."""

    field: SdfFieldSpec
    proposals: tuple[SdfFieldSpec, ...]
    render: RenderSpec


def _points(origins, dirs, s_edges, render: RenderSpec):
    """Bin midpoints in contracted space [R, n, 3] and metric bin edges [R, n+1]."""
    t_edges = s_to_t(s_edges, render.near, render.far)
    t_mid = 0.5 * (t_edges[..., 1:] + t_edges[..., :-1])
    x = origins[:, None, :] + t_mid[..., None] * dirs[:, None, :]
    return contract(x, xp=jnp), t_edges


RESAMPLE_PADDING = 1e-4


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


def render_rays(
    params: dict, specs: FieldSpecs, origins, dirs, betas, key=None, anneal=1.0
) -> dict:
    """Render rays; `params` = {"field": ..., "proposals": [...]}, `betas` one per level + final.

    With `key=None` the proposal resampling is deterministic (evaluation); with a key it is
    stratified-jittered (training). `anneal` flattens the proposal histograms before they are
    sampled (`resampling_weights`; 1 at evaluation). Returns rgb, depth, acc, normal [R, 3]
    (expected unit normal), the histograms for the interlevel loss and the final samples' SDF
    gradients.
    """
    render = specs.render
    num_rays = origins.shape[0]
    s_edges = jnp.broadcast_to(
        jnp.linspace(0.0, 1.0, render.proposal_samples[0] + 1),
        (num_rays, render.proposal_samples[0] + 1),
    )
    next_counts = (*render.proposal_samples[1:], render.final_samples)
    keys = (
        [None] * len(next_counts) if key is None else list(jax.random.split(key, len(next_counts)))
    )
    s_props, w_props = [], []
    for level, (spec, count) in enumerate(zip(specs.proposals, next_counts, strict=True)):
        z, t_edges = _points(origins, dirs, s_edges, render)
        f, _ = sdf_and_features(params["proposals"][level], spec, z)
        weights = compute_alpha_weights(laplace_density(f, betas[level]), t_edges)
        s_props.append(s_edges)
        w_props.append(weights)
        s_edges = jax.lax.stop_gradient(
            stepfun.sample_intervals(
                keys[level],
                s_edges,
                resampling_weights(jax.lax.stop_gradient(weights), s_edges, anneal),
                count,
                domain=(0.0, 1.0),
            )
        )
    z, t_edges = _points(origins, dirs, s_edges, render)
    f, feat, grad = sdf_with_gradient(params["field"], specs.field, z)
    weights = compute_alpha_weights(laplace_density(f, betas[-1]), t_edges)
    normals = safe_normalize(grad)
    diffuse, specular = colour_logits(
        params["field"], specs.field, feat, normals, jnp.broadcast_to(dirs[:, None, :], z.shape)
    )
    background = 0.0 if render.background is None else jnp.asarray(render.background)
    out = composite(weights, jax.nn.sigmoid(diffuse + specular), t_edges, background)
    return {
        "rgb": out.rgb,
        "depth": out.depth,
        "acc": out.acc,
        "normal": jnp.sum(weights[..., None] * normals, axis=-2),
        "s_final": s_edges,
        "w_final": weights,
        "s_props": s_props,
        "w_props": w_props,
        "sdf_grad": grad,
    }

"""Volume rendering of BakedSDF's field along rays, with proposal sampling.

Per ray: `len(proposal_samples)` proposal levels, each a small SDF field whose VolSDF density
(with its own beta) gives a histogram over normalised distance s (ray_spacing.py); the next
level's bins are drawn from it (proposal_sampling.py, positions not trained); the final level
evaluates the main field with its gradient, so it also yields normals and eikonal samples.
Shapes: origins / dirs [R, 3] (unit directions), outputs [R, ...].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline.proposal_sampling import (
    RESAMPLE_PADDING,
    proposal_anneal,
    ray_points,
    resampling_weights,
    sample_along_proposals,
)
from pipeline.sdf_field import (
    SdfFieldSpec,
    colour_logits,
    laplace_density,
    safe_normalize,
    sdf_and_features,
    sdf_with_gradient,
)
from pipeline.volume_rendering import composite, compute_alpha_weights

__all__ = [
    "RESAMPLE_PADDING",
    "FieldSpecs",
    "RenderSpec",
    "proposal_anneal",
    "render_rays",
    "resampling_weights",
]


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

    def proposal_level(level: int):
        def weigh(z, t_edges):
            f, _ = sdf_and_features(params["proposals"][level], specs.proposals[level], z)
            return compute_alpha_weights(laplace_density(f, betas[level]), t_edges)

        return weigh

    s_edges, s_props, w_props = sample_along_proposals(
        [proposal_level(level) for level in range(len(specs.proposals))],
        (*render.proposal_samples[1:], render.final_samples),
        origins,
        dirs,
        render.near,
        render.far,
        render.proposal_samples[0],
        key,
        anneal,
    )
    z, t_edges = ray_points(origins, dirs, s_edges, render.near, render.far)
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

"""Volume rendering of Zip-NeRF's density field along rays, with its proposal levels.

Per ray: `len(proposal_samples)` proposal levels, each a small density field whose histogram
over normalised distance s places the next level's bins (proposal_sampling.py); the final level
evaluates the main density field and its view-dependent colour. Shapes: origins / dirs [R, 3]
(unit directions), outputs [R, ...].
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp

from pipeline.density_field import DensityFieldSpec, density_and_features
from pipeline.proposal_sampling import ray_points, sample_along_proposals
from pipeline.sdf_rendering import RenderSpec
from pipeline.view_colour import view_colour
from pipeline.volume_rendering import composite, compute_alpha_weights


@dataclass(frozen=True)
class DensitySpecs:
    """The static specs of the density field, of each proposal level, and of the sampling."""

    field: DensityFieldSpec
    proposals: tuple[DensityFieldSpec, ...]
    render: RenderSpec


def proposal_levels(proposal_params, specs: DensitySpecs) -> list:
    """The proposal levels as `proposal_sampling.Level` functions (z, t_edges) -> weights."""

    def level(index: int):
        def weigh(z, t_edges):
            sigma, _ = density_and_features(proposal_params[index], specs.proposals[index], z)
            return compute_alpha_weights(sigma, t_edges)

        return weigh

    return [level(index) for index in range(len(specs.proposals))]


def render_density_rays(params: dict, specs: DensitySpecs, origins, dirs, key=None, anneal=1.0):
    """Render rays; `params` = {"field": ..., "proposals": [...]}.

    `key=None` resamples deterministically (evaluation), a key jitters (training); `anneal`
    flattens the proposal histograms early in training (proposal_sampling.resampling_weights).
    Returns rgb [R, 3], depth, acc [R], and the histograms for the interlevel loss.
    """
    render = specs.render
    s_edges, s_props, w_props = sample_along_proposals(
        proposal_levels(params["proposals"], specs),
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
    sigma, feature = density_and_features(params["field"], specs.field, z)
    weights = compute_alpha_weights(sigma, t_edges)
    spec = specs.field
    rgb = view_colour(
        params["field"]["colour"],
        feature,
        jnp.broadcast_to(dirs[:, None, :], z.shape),
        spec.sh_degree,
    )
    background = 0.0 if render.background is None else jnp.asarray(render.background)
    out = composite(weights, rgb, t_edges, background)
    return {
        "rgb": out.rgb,
        "depth": out.depth,
        "acc": out.acc,
        "s_final": s_edges,
        "w_final": weights,
        "s_props": s_props,
        "w_props": w_props,
    }

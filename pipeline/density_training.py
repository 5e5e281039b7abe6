"""Training Zip-NeRF's density field (BOG's proposal stage) in the shared loop.

Loss: photometric L2 + `interlevel_weight` * Zip-NeRF's anti-aliased proposal loss (each
proposal level's histogram blurred by a box of half-width `blur_radii[k]` in s, resampled onto
the final bins, must cover the final weights; stepfun.antialiased_interlevel_loss, stop-gradient
on the final histogram). The proposal levels are what BOG keeps: opacity_rendering.py samples
its voxels inside the intervals they hand over.

Zip-NeRF's two regularisers against floaters are options: mip-NeRF 360's distortion loss on the
final weights (`distortion_weight`, in s) and the normalised weight decay of the hash tables
(`grid_decay` * sum over levels of the mean squared table entry, `grid_decay_loss`).
Not Zip-NeRF in full: no multisampled (spiral) anti-aliased hash features; the proposal
sampling, annealing, blurred interlevel loss and hash-grid density are its.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline import field_training, stepfun
from pipeline.checkpoints import CheckpointSink
from pipeline.config import ProposalConfig
from pipeline.density_field import DensityFieldSpec, init_density_field
from pipeline.density_rendering import DensitySpecs, render_density_rays
from pipeline.distortion_loss import distortion_loss
from pipeline.field_training import TrainProgress, TrainResult, grid_spec
from pipeline.hash_encoding import HashGridSpec
from pipeline.proposal_sampling import proposal_anneal
from pipeline.ray_batches import PixelSet, RayBatch
from pipeline.sdf_rendering import RenderSpec


def build_density_specs(
    config: ProposalConfig, background: tuple[float, float, float] | None
) -> DensitySpecs:
    main = DensityFieldSpec(grid_spec(config.grid), config.hidden, config.depth, config.bottleneck)
    proposal = DensityFieldSpec(grid_spec(config.proposal_grid), hidden=32, depth=1, colour=False)
    render = RenderSpec(
        config.near, config.far, tuple(config.proposal_samples), config.final_samples, background
    )
    return DensitySpecs(main, (proposal,) * len(config.proposal_samples), render)


def init_density_params(key, specs: DensitySpecs) -> dict:
    keys = jax.random.split(key, 1 + len(specs.proposals))
    return {
        "field": init_density_field(keys[0], specs.field),
        "proposals": [
            init_density_field(k, s) for k, s in zip(keys[1:], specs.proposals, strict=True)
        ],
    }


@dataclass(frozen=True)
class DensityModel:
    """Zip-NeRF's density field as a `field_training.FieldModel`."""

    specs: DensitySpecs
    config: ProposalConfig
    subrays: int = 1

    def init_params(self, key, frozen=None) -> dict:
        return init_density_params(key, self.specs)

    def loss(self, params, frozen, batch: RayBatch, key, progress):
        del frozen
        out = render_density_rays(
            params, self.specs, batch.origins, batch.dirs, key, anneal=proposal_anneal(progress)
        )
        mse = jnp.mean((out["rgb"] - batch.rgb) ** 2)
        interlevel = stepfun.antialiased_interlevel_loss(
            out["s_final"], out["w_final"], out["s_props"], out["w_props"], self.config.blur_radii
        )
        distortion = jnp.mean(distortion_loss(out["s_final"], out["w_final"]))
        decay = grid_decay_loss(params["field"]["grid"], self.specs.field.grid) + sum(
            grid_decay_loss(level["grid"], spec.grid)
            for level, spec in zip(params["proposals"], self.specs.proposals, strict=True)
        )
        config = self.config
        loss = (
            mse
            + config.interlevel_weight * interlevel
            + config.distortion_weight * distortion
            + config.grid_decay * decay
        )
        return loss, {
            "mse": mse,
            "interlevel": interlevel,
            "distortion": distortion,
            "grid_decay": decay,
        }

    def render(self, params, frozen, origins, dirs) -> dict:
        del frozen
        out = render_density_rays(params, self.specs, origins, dirs)
        return {k: out[k] for k in ("rgb", "depth", "acc")}

    def schedule(self, progress) -> dict:
        return {"anneal": proposal_anneal(progress)}


def grid_decay_loss(tables, spec: HashGridSpec):
    """Zip-NeRF's normalised weight decay: the sum over levels of each level's mean squared
    entry, so a small coarse level weighs as much as a large fine one."""
    total, start = 0.0, 0
    for size in spec.table_sizes:
        total = total + jnp.mean(tables[start : start + size] ** 2)
        start += size
    return total


def train_density_field(
    pixels: PixelSet,
    config: ProposalConfig,
    background: tuple[float, float, float] | None,
    *,
    seed: int = 0,
    progress: Callable[[TrainProgress], None] | None = None,
    checkpoints: CheckpointSink | None = None,
    stop_after: int | None = None,
    mesh=None,
) -> TrainResult:
    """Train the density field and its proposal levels (field_training.train_field)."""
    return field_training.train_field(
        DensityModel(build_density_specs(config, background), config),
        pixels,
        config,
        seed=seed,
        progress=progress,
        checkpoints=checkpoints,
        stop_after=stop_after,
        mesh=mesh,
    )


def render_density_image(params, specs: DensitySpecs, config: ProposalConfig, camera) -> dict:
    """rgb, depth, acc of one camera as [H, W, ...]."""
    return field_training.render_model_image(
        DensityModel(specs, config), params, {}, camera, config.render_chunk
    )

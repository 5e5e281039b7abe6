"""Training BakedSDF's field: its losses and its `FieldModel` for the shared loop.

Loss (methods.md): photometric L2 + `eikonal_weight` * E[(|grad f| - 1)^2] (on the final ray
samples and on random points of contracted space) + `interlevel_weight` * the proposal loss;
where the poses stage found sparse SfM points, also `point_weight` * E|f(c(p))| over a random
`point_samples` of them, for the field and each proposal level (Geo-NeuS's sparse-point SDF
loss; not in BakedSDF). It is what lets an unbounded scene's field find surfaces outside its
starting ball: there f starts at ~0.5 contracted units, where density and its gradient are
~exp(-f / beta), and the photometric loss alone paints the ground on the far dome instead.
The optimiser, the jitted step, the loop with checkpoints and resume, data parallelism and
chunked image rendering are the shared ones of `field_training.py`; this module keeps the
BakedSDF-shaped entry points (`train_sdf_field`, `make_train_step(specs, ...)`, ...) over them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from pipeline import field_training, point_shape, stepfun
from pipeline.cameras import Camera
from pipeline.checkpoints import CheckpointSink
from pipeline.config import FieldConfig
from pipeline.contraction import contract
from pipeline.field_training import (
    TrainProgress,
    TrainResult,
    grid_spec,
    learning_rate,
    make_optimizer,
    psnr,
)
from pipeline.ray_batches import PixelSet, RayBatch
from pipeline.sdf_field import (
    SdfFieldSpec,
    annealed_beta,
    init_sdf_field,
    sdf_and_features,
    sdf_with_gradient,
)
from pipeline.sdf_rendering import FieldSpecs, RenderSpec, proposal_anneal, render_rays

__all__ = [
    "SdfModel",
    "TrainProgress",
    "TrainResult",
    "betas_at",
    "build_specs",
    "grid_spec",
    "init_params",
    "init_state",
    "learning_rate",
    "loss_fn",
    "make_optimizer",
    "make_train_step",
    "point_loss",
    "psnr",
    "render_image",
    "train_sdf_field",
]


def build_specs(config: FieldConfig, background: tuple[float, float, float] | None) -> FieldSpecs:
    """Static specs of the field, its proposal levels and the sampling."""
    # A masked scene (a background colour) is one object; an unbounded one also has a far dome.
    shell = None if background is not None else config.init_shell_radius
    shape_grid = 0 if background is not None else config.point_shape_grid
    main = SdfFieldSpec(
        grid_spec(config.grid),
        config.hidden,
        config.depth,
        config.bottleneck,
        sphere_radius=config.init_radius,
        shell_radius=shell,
        shape_grid=shape_grid,
    )
    proposal = SdfFieldSpec(
        grid_spec(config.proposal_grid),
        hidden=32,
        depth=1,
        colour=False,
        sphere_radius=config.init_radius,
        shell_radius=shell,
        shape_grid=shape_grid,
    )
    render = RenderSpec(
        config.near, config.far, tuple(config.proposal_samples), config.final_samples, background
    )
    return FieldSpecs(main, (proposal,) * len(config.proposal_samples), render)


def init_params(key, specs: FieldSpecs) -> dict:
    keys = jax.random.split(key, 1 + len(specs.proposals))
    return {
        "field": init_sdf_field(keys[0], specs.field),
        "proposals": [init_sdf_field(k, s) for k, s in zip(keys[1:], specs.proposals, strict=True)],
    }


def with_shape(params: dict, frozen: dict) -> dict:
    """`params` with `frozen["shape"]` as every level's starting shape (unchanged when
    `frozen` has none, as for params that carry their own)."""
    if "shape" not in frozen:
        return params
    shape = frozen["shape"]
    return {
        "field": {**params["field"], "shape": shape},
        "proposals": [{**level, "shape": shape} for level in params["proposals"]],
    }


def without_shape(params: dict) -> dict:
    """`params` less the levels' starting shapes: what the optimiser trains."""

    def strip(level: dict) -> dict:
        return {k: v for k, v in level.items() if k != "shape"}

    return {"field": strip(params["field"]), "proposals": [strip(p) for p in params["proposals"]]}


def betas_at(config: FieldConfig, progress) -> tuple:
    return tuple(annealed_beta(progress, config.beta_0, b1) for b1 in config.beta_1)


def loss_fn(
    params, specs: FieldSpecs, config: FieldConfig, batch: RayBatch, key, progress, points=None
):
    """Scalar loss and a dict of its parts; `points` [P, 3] normalised SfM points or None."""
    k_render, k_points = jax.random.split(key)
    out = render_rays(
        params,
        specs,
        batch.origins,
        batch.dirs,
        betas_at(config, progress),
        k_render,
        anneal=proposal_anneal(progress),
    )
    mse = jnp.mean((out["rgb"] - batch.rgb) ** 2)
    grads = out["sdf_grad"].reshape(-1, 3)
    if config.eikonal_points:
        z = jax.random.uniform(k_points, (config.eikonal_points, 3), minval=-2.0, maxval=2.0)
        grads = jnp.concatenate([grads, sdf_with_gradient(params["field"], specs.field, z)[2]])
    eikonal = jnp.mean((jnp.linalg.norm(grads, axis=-1) - 1.0) ** 2)
    interlevel = stepfun.interlevel_loss(
        out["s_final"], out["w_final"], out["s_props"], out["w_props"]
    )
    loss = mse + config.eikonal_weight * eikonal + config.interlevel_weight * interlevel
    parts = {"mse": mse, "eikonal": eikonal, "interlevel": interlevel}
    if points is not None and config.point_weight > 0:
        k_sparse = jax.random.fold_in(key, 2)  # not a third split: keeps runs without points
        picked = points[jax.random.randint(k_sparse, (config.point_samples,), 0, len(points))]
        parts["points"] = point_loss(params, specs, picked)
        loss = loss + config.point_weight * parts["points"]
    return loss, parts


def point_loss(params, specs: FieldSpecs, points) -> jax.Array:
    """Mean |f| at normalised surface points [P, 3], over the field and its proposal levels
    (each level is an SDF whose zero set should pass through them)."""
    z = contract(points, jnp)
    levels = [(params["field"], specs.field)]
    levels += list(zip(params["proposals"], specs.proposals, strict=True))
    return sum(jnp.mean(jnp.abs(sdf_and_features(p, s, z)[0])) for p, s in levels) / len(levels)


@dataclass(frozen=True)
class SdfModel:
    """BakedSDF's field as a `field_training.FieldModel`: one jittered ray per pixel."""

    specs: FieldSpecs
    config: FieldConfig
    subrays: int = 1

    def init_params(self, key, frozen=None) -> dict:
        # The starting shape is not trained: it travels in `frozen` (`frozen_inputs`).
        return without_shape(init_params(key, self.specs))

    def loss(self, params, frozen, batch: RayBatch, key, progress):
        # BakedSDF trains its proposal levels jointly; `frozen` holds the SfM points and the
        # starting shape.
        points = frozen.get("points")
        params = with_shape(params, frozen)
        return loss_fn(params, self.specs, self.config, batch, key, progress, points)

    def render(self, params, frozen, origins, dirs) -> dict:
        params = with_shape(params, frozen)
        out = render_rays(params, self.specs, origins, dirs, betas_at(self.config, 1.0))
        return {k: out[k] for k in ("rgb", "depth", "acc", "normal")}

    def schedule(self, progress) -> dict:
        config = self.config
        return {"beta": annealed_beta(progress, config.beta_0, config.beta_1[-1])}


def make_train_step(specs: FieldSpecs, config: FieldConfig, optimizer, mesh=None) -> Callable:
    """A jitted `step(state, batch, key) -> (state, metrics)` (field_training.make_train_step)."""
    return field_training.make_train_step(SdfModel(specs, config), config, optimizer, mesh)


def init_state(key, specs: FieldSpecs, optimizer) -> dict:
    return field_training.init_state(SdfModel(specs, FieldConfig()), key, optimizer)


def train_sdf_field(
    pixels: PixelSet,
    config: FieldConfig,
    background: tuple[float, float, float] | None,
    *,
    seed: int = 0,
    progress: Callable[[TrainProgress], None] | None = None,
    checkpoints: CheckpointSink | None = None,
    stop_after: int | None = None,
    mesh=None,
    points: np.ndarray | None = None,
) -> TrainResult:
    """Train on `pixels` for `config.steps` steps (field_training.train_field), resuming from
    `checkpoints` if it has one; `stop_after` and `mesh` as there. `points` [P, 3]: sparse
    surface points in normalised coordinates (the poses stage's), for the point loss."""
    specs = build_specs(config, background)
    frozen = frozen_inputs(points, config, specs)
    result = field_training.train_field(
        SdfModel(specs, config),
        pixels,
        config,
        frozen=frozen,
        seed=seed,
        progress=progress,
        checkpoints=checkpoints,
        stop_after=stop_after,
        mesh=mesh,
    )
    # The saved field carries its starting shape, so every later stage evaluates the same f.
    result.params = with_shape(result.params, frozen)
    return result


def frozen_inputs(points: np.ndarray | None, config: FieldConfig, specs: FieldSpecs) -> dict:
    """The training state's fixed part: the SfM points the point loss reads (unless there
    are none or its weight is 0), and with `shape_grid` the starting shape drawn from the
    points (point_shape.distance_grid; the ball when there are none)."""
    frozen = {}
    has_points = points is not None and len(points) > 0
    if has_points and config.point_weight > 0:
        frozen["points"] = jnp.asarray(points, jnp.float32)
    if specs.field.shape_grid:
        shape = point_shape.distance_grid(
            points if has_points else None,
            specs.field.shape_grid,
            config.point_shape_radius,
            config.init_radius,
        )
        frozen["shape"] = jnp.asarray(shape)
    return frozen


def render_image(params, specs: FieldSpecs, config: FieldConfig, camera: Camera) -> dict:
    """Render one camera at the end-of-training beta: rgb, depth, acc, normal as [H, W, ...]."""
    return field_training.render_model_image(
        SdfModel(specs, config), params, {}, camera, config.render_chunk
    )

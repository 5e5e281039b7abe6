"""Fitting BOG's triplane + voxel appearance (pipeline/volume_textures.py) to the training photos,
8-bit quantisation in the loop.

Terms: the training pixels are appearance_fitting's `Pixels` (for pixel n the face corners
`corners[n]`, `barycentric[n]`, the unit view direction `dirs[n]`, `hit[n]`, the photo's
`rgb[n]`; `near` is unused: volume textures give every surface point all lobes) and the mesh's
`vertices` [V, 3] in normalised world coordinates. A pixel's *surface point* is the
barycentric blend of its face corners, contracted (`volume_textures.surface_points`); it is
computed once for every pixel before the loop.

Parameters are the logits of `volume_textures.init_params`: `planes` [3, P, P, C], `voxels`
[V, V, V, C], `clear` [3]. A texel is `quantise(sigmoid(logit))`, rounded to 8 bits in the forward
pass with the straight-through gradient, so training renders exactly the bytes `to_uint8`
exports. Loss and schedule are model A's (pipeline/appearance_fitting.py): Barron's robust loss
at alpha = 0, c = 1/5, over a batch drawn uniformly from all pixels, pixels that hit nothing
drawn in the fitted clear colour, the learning rate log-linear from `lr_init` to `lr_final`.
The optimiser is dense Adam with decoupled weight decay (optax.adamw): a step reads and writes
every texel and its two moments (the tables are small next to model A's per-vertex tables of a
large mesh), and weight decay pulls every logit towards 0, the neutral texel 0.5, which adds
nothing to a feature. Data-parallel over the devices of a mesh as model A (pixel_sharding.py).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from pipeline import appearance_fitting, data_parallel
from pipeline.appearance_fitting import (
    FitProgress,
    FitResult,
    Pixels,
    learning_rate,
    quantise,
    robust_loss,
    run_fit,
)
from pipeline.config import AppearanceConfig
from pipeline.pixel_sharding import (
    batch_mean,
    parallel_fit_step,
    shard_pixels,
    single_device_mesh,
)
from pipeline.volume_textures import logit_texel, shade_points, surface_points

POINT_CHUNK = 1 << 18  # pixels per call when computing surface points

_surface_points = jax.jit(surface_points)


def pixel_points(pixels: Pixels, vertices: np.ndarray) -> np.ndarray:
    """[N, 3] float32 contracted surface point of every pixel (0 for pixels that hit nothing)."""
    vertices = jnp.asarray(vertices, jnp.float32)
    out = np.zeros((len(pixels), 3), np.float32)
    for start in range(0, len(pixels), POINT_CHUNK):
        part = slice(start, min(start + POINT_CHUNK, len(pixels)))
        count = part.stop - part.start
        # Padded to the full chunk: one compilation for every call.
        corners = np.zeros((POINT_CHUNK, 3), np.int32)
        barycentric = np.zeros((POINT_CHUNK, 3), np.float32)
        corners[:count], barycentric[:count] = pixels.corners[part], pixels.barycentric[part]
        out[part] = np.asarray(_surface_points(vertices, corners, barycentric))[:count]
    return np.where(pixels.hit[:, None], out, 0.0)


def pixel_data(pixels: Pixels, vertices: np.ndarray) -> dict:
    """What the loop samples batches from: `points` [N, 3] (pixel_points), `dirs` [N, 3], `hit`
    [N], `rgb` [N, 3], as host arrays."""
    return {
        "points": pixel_points(pixels, vertices),
        "dirs": pixels.dirs,
        "hit": pixels.hit,
        "rgb": pixels.rgb,
    }


def render_params(params: dict, batch: dict) -> jnp.ndarray:
    """RGB [N, 3] of a batch (a dict of `points`, `dirs`, `hit`) from the logits: 8-bit texels
    made only at the taps the batch reads, features summed, decoded and shaded as the viewer
    does; the clear colour where a pixel hits nothing."""
    rgb = shade_points(
        params["planes"], params["voxels"], batch["points"], batch["dirs"], logit_texel
    )
    clear = quantise(jax.nn.sigmoid(params["clear"]))
    return jnp.where(batch["hit"][:, None], rgb, clear)


def loss_fn(params: dict, batch: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(robust loss, MSE) of a batch."""
    residual = render_params(params, batch) - batch["rgb"]
    return jnp.mean(robust_loss(residual)), jnp.mean(jnp.square(residual))


def to_uint8(params: dict) -> dict:
    """The exported bytes: uint8 `planes` [3, P, P, C], `voxels` [V, V, V, C], `clear` [3],
    exactly the texels `render_params` renders (appearance_fitting.to_uint8)."""
    return appearance_fitting.to_uint8(params)


def optimiser(config: AppearanceConfig) -> optax.GradientTransformation:
    """Adam with decoupled weight decay on model A's learning-rate schedule."""
    return optax.adamw(learning_rate(config), weight_decay=config.weight_decay)


def texture_update(config: AppearanceConfig) -> tuple[optax.GradientTransformation, Callable]:
    """The optimiser and one device's part of a step on its rows of the batch
    (pixel_sharding.py): the gradient of the whole batch's loss, the same on every replica."""
    tx = optimiser(config)

    def update(params, state, batch):
        (loss, mse), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        loss, mse, grads = batch_mean((loss, mse, grads))
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss, mse

    return tx, update


def fit_textures(
    pixels: Pixels,
    vertices: np.ndarray,
    initial: dict,
    config: AppearanceConfig,
    *,
    seed: int = 0,
    progress: Callable[[FitProgress], None] | None = None,
    mesh: Mesh | None = None,
) -> FitResult:
    """Optimise `initial` logits (volume_textures.init_params) against every pixel of the mesh
    with `vertices` [V, 3] for `config.steps` steps, data-parallel over the devices of `mesh`
    (default: one device); float32 logits in the result."""
    mesh = mesh if mesh is not None else single_device_mesh()
    shards = shard_pixels(pixel_data(pixels, vertices), mesh)
    params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float32), initial)
    tx, update = texture_update(config)
    step_fn = parallel_fit_step(update, mesh, config.batch_pixels)
    state = data_parallel.replicate(tx.init(params), mesh)
    params = data_parallel.replicate(params, mesh)
    return run_fit(step_fn, params, state, shards, config, seed, progress)

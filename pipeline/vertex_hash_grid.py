"""BakedSDF's hash-grid parameterisation of the per-vertex appearance (methods.md, "BakedSDF 4":
for meshes of hundreds of millions of vertices), `appearance.parameterisation=hash_grid`.

Terms: a vertex's attributes are the 24 logits model A stores per vertex
(appearance_fitting.py: `diffuse` [3], `mean` [3, 3], `colour` [3, 3], `sharpness` [3]),
predicted from the vertex's position instead of stored: the Instant-NGP encoding
(hash_encoding.py) of the contracted position, `(c(x) + 2) / 4`, then an MLP with one swish
hidden layer (`appearance.hash_hidden`) to the 24 logits. The trained state is the tables and
the MLP: it grows with the grid, not with the mesh. `vertex_logits` evaluates them at every
vertex for export, and from there everything is model A's (8-bit codes, glTF, viewer).

Quantisation in the loop, as model A: a step evaluates the logits at its batch's vertices only,
makes their 8-bit codes with the straight-through estimator and renders the batch exactly as
model A renders per-vertex codes (`appearance_fitting.loss_fn`), so the exported bytes are the
trained ones, up to float rounding between the batch's and the whole mesh's evaluation of the
same function (which can move a code by one step, rarely: a test bounds it).

Initialisation: the MLP's output bias holds the starting lobes (model A's colour 0.01 and
middling sharpness; three fixed directions where model A draws random ones per vertex, which a
grid cannot hold) and the mean starting diffuse logit; then
`appearance.hash_init_steps` steps fit the diffuse colour to the field's colour at the vertices
(squared error of the codes, batches of vertices, nothing rendered). The optimiser is dense
AdamW (optax) on model A's schedule; data-parallel over a mesh as every appearance fit
(pixel_sharding.py).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from pipeline import appearance_fitting as af
from pipeline import data_parallel
from pipeline.config import AppearanceConfig
from pipeline.contraction import contract
from pipeline.field_training import grid_spec
from pipeline.hash_encoding import HashGridSpec, encode, feature_dim, init_hash_tables
from pipeline.mlp import apply_mlp, init_mlp
from pipeline.pixel_sharding import (
    batch_mean,
    parallel_fit_step,
    shard_pixels,
    single_device_mesh,
)
from pipeline.spherical_gaussians import KEYS, NEAR_LOBES

# The 24 logits, in order: diffuse 3, mean 3 x 3, colour 3 x 3, sharpness 3.
SHAPES = {"diffuse": (3,), "mean": (NEAR_LOBES, 3), "colour": (NEAR_LOBES, 3),
          "sharpness": (NEAR_LOBES,)}  # fmt: skip
OUTPUTS = sum(int(np.prod(shape)) for shape in SHAPES.values())
EXPORT_CHUNK = 1 << 17  # vertices per call when evaluating the whole mesh
# The starting lobe directions, the same for every vertex (model A's init_params draws random
# ones per vertex).
START_MEANS = np.array([[1.0, 1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, -1.0, -1.0]]) / np.sqrt(3.0)


def grid_points(vertices) -> jnp.ndarray:
    """[V, 3] vertices (normalised world) -> the hash grid's inputs in [0, 1]^3."""
    return (contract(jnp.asarray(vertices, jnp.float32), jnp) + 2.0) / 4.0


def split_logits(out: jnp.ndarray) -> dict:
    """[N, 24] decoder outputs -> model A's per-vertex logits {key: [N, ...]}."""
    parts, start = {}, 0
    for key, shape in SHAPES.items():
        size = int(np.prod(shape))
        parts[key] = out[:, start : start + size].reshape(len(out), *shape)
        start += size
    return parts


def vertex_logits(params: dict, points: jnp.ndarray, spec: HashGridSpec) -> dict:
    """Model A's logits at grid points [N, 3] (`grid_points`)."""
    return split_logits(apply_mlp(params["decoder"], encode(params["grid"], points, spec)))


def init_params(key, spec: HashGridSpec, hidden: int, diffuse: np.ndarray, clear) -> dict:
    """Tables, decoder and clear logit; the decoder's output bias starts every vertex at
    the starting lobes and the mean of `diffuse` [V, 3] (the field's vertex colours)."""
    k_grid, k_mlp = jax.random.split(key)
    decoder = init_mlp(k_mlp, (feature_dim(spec), hidden, OUTPUTS))
    bias = {
        "diffuse": af._logit(np.asarray(diffuse, np.float32).mean(axis=0)),
        "mean": af._logit((START_MEANS + 1.0) / 2.0),
        "colour": np.full((NEAR_LOBES, 3), af._logit(np.array(0.01)), np.float32),
        "sharpness": np.zeros(NEAR_LOBES, np.float32),
    }
    decoder[-1]["b"] = jnp.concatenate([jnp.ravel(jnp.asarray(bias[k])) for k in SHAPES])
    return {
        "grid": init_hash_tables(k_grid, spec),
        "decoder": decoder,
        "clear": jnp.asarray(af._logit(np.asarray(clear, np.float32))),
    }


def optimiser(config: AppearanceConfig) -> optax.GradientTransformation:
    return optax.adamw(af.learning_rate(config), weight_decay=config.weight_decay)


def fit_initial_diffuse(params: dict, points, diffuse, config: AppearanceConfig, spec, seed=0):
    """`config.hash_init_steps` Adam steps of the codes' squared error against the field's
    vertex colours `diffuse` [V, 3], batches of `batch_pixels` vertices."""
    if config.hash_init_steps == 0:
        return params
    tx = optax.adam(config.lr_init)
    target = jnp.asarray(diffuse, jnp.float32)
    count = len(target)

    @jax.jit
    def step(params, state, key):
        index = jax.random.randint(key, (config.batch_pixels,), 0, count)

        def loss(params):
            logits = vertex_logits(params, points[index], spec)["diffuse"]
            return jnp.mean(jnp.square(jax.nn.sigmoid(logits) - target[index]))

        grads = jax.grad(loss)(params)
        updates, state = tx.update(grads, state, params)
        return optax.apply_updates(params, updates), state

    state = tx.init(params)
    root = jax.random.PRNGKey(seed)
    for i in range(config.hash_init_steps):
        params, state = step(params, state, jax.random.fold_in(root, i))
    return params


def hash_update(config: AppearanceConfig, spec: HashGridSpec, tx) -> Callable:
    """One device's part of a step on its rows of the batch (pixel_sharding.py). The state
    carries the grid points of every vertex (`positions`), which it never changes."""

    def update(params, state, batch):
        positions = state["positions"]
        flat = batch["corners"].reshape(-1)
        # This device's vertices (padding ids clamp to a real vertex, which no corner uses).
        rows, local = jnp.unique(
            flat, size=flat.size, fill_value=len(positions), return_inverse=True
        )
        local_batch = batch | {"corners": local.reshape(-1, 3).astype(jnp.int32)}

        def batch_loss(params):
            logits = vertex_logits(params, positions[rows], spec)
            return af.loss_fn(logits | {"clear": params["clear"]}, local_batch)

        (loss, mse), grads = jax.value_and_grad(batch_loss, has_aux=True)(params)
        loss, mse, grads = batch_mean((loss, mse, grads))
        updates, opt = tx.update(grads, state["opt"], params)
        params = optax.apply_updates(params, updates)
        return params, {"opt": opt, "positions": positions}, loss, mse

    return update


def mesh_logits(params: dict, vertices: np.ndarray, spec: HashGridSpec) -> dict:
    """Model A's per-vertex logits (numpy, with `clear`) of every vertex [V, 3]: what the
    stage quantises and exports."""
    evaluate = jax.jit(vertex_logits, static_argnums=2)
    points = np.asarray(grid_points(vertices))
    parts = []
    for start in range(0, len(points), EXPORT_CHUNK):
        chunk = points[start : start + EXPORT_CHUNK]
        padded = np.zeros((EXPORT_CHUNK, 3), np.float32)  # one compilation for every chunk
        padded[: len(chunk)] = chunk
        logits = evaluate(params, jnp.asarray(padded), spec)
        parts.append({k: np.asarray(v)[: len(chunk)] for k, v in logits.items()})
    out = {k: np.concatenate([p[k] for p in parts]) for k in KEYS}
    return out | {"clear": np.asarray(params["clear"])}


def fit_hash_grid(
    pixels: af.Pixels,
    vertices: np.ndarray,
    diffuse: np.ndarray,
    clear: np.ndarray,
    config: AppearanceConfig,
    *,
    seed: int = 0,
    progress: Callable[[af.FitProgress], None] | None = None,
    mesh: Mesh | None = None,
) -> tuple[af.FitResult, dict]:
    """Fit the hash grid to every pixel (`pixels` of the mesh with `vertices` [V, 3]),
    starting from the field's vertex colours `diffuse` [V, 3] and the `clear` colour [3].
    Returns the fit, whose `params` are the per-vertex logits of every vertex (model A's
    layout, for `appearance_fitting.to_uint8`), and the trained grid and decoder."""
    mesh = mesh if mesh is not None else single_device_mesh()
    spec = grid_spec(config.hash_grid)
    points = grid_points(vertices)
    params = init_params(jax.random.PRNGKey(seed), spec, config.hash_hidden, diffuse, clear)
    params = fit_initial_diffuse(params, points, diffuse, config, spec, seed)
    tx = optimiser(config)
    shards = shard_pixels({name: getattr(pixels, name) for name in af.Pixels.__annotations__}, mesh)
    state = data_parallel.replicate({"opt": tx.init(params), "positions": points}, mesh)
    step_fn = parallel_fit_step(hash_update(config, spec, tx), mesh, config.batch_pixels)
    params = data_parallel.replicate(params, mesh)
    result = af.run_fit(step_fn, params, state, shards, config, seed, progress)
    trained = result.params
    result.params = mesh_logits(trained, vertices, spec)
    return result, trained

"""Fitting the per-vertex spherical Gaussians to the training photos (BakedSDF "Appearance
optimisation"), 8-bit quantisation in the loop.

Terms: `Pixels` are every training pixel as the rasteriser saw it: for pixel n, `corners[n]`
the three vertex ids of the face it hits (0 where it hits nothing), `barycentric[n]`, the unit
view direction `dirs[n]`, `near[n]` (the face gets 3 lobes), `hit[n]` and the photo's `rgb[n]`.
A pixel that hits nothing is drawn in one global clear colour, fitted too.

Parameters are unbounded logits `p`; a code is `u = sigmoid(p)` quantised to 8 bits with a
straight-through estimator, `q = round(255 u) / 255 + (u - stop_gradient(u))`, so the forward pass
always renders the 8-bit values the exported file will hold (and the gradient is that of `u`).
The loss is Barron's (2019) robust loss at alpha = 0, `log(0.5 (x / c)^2 + 1)` with c = 1/5, per
channel, averaged over a batch of pixels drawn uniformly from all views. Adam (lazy: it updates
the batch's vertices only, see below; decoupled weight decay), the learning rate decaying
log-linearly from `lr_init` to `lr_final` (BakedSDF: 1e-3 -> 1e-4 -> 1e-5 over 150k steps,
1e-4 at the middle). Data-parallel over the devices of a mesh (pixel_sharding.py): each device
draws its rows of every batch from its own share of the pixels; one device is the default.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax
from jax.sharding import Mesh

from pipeline import data_parallel
from pipeline.cameras import Camera
from pipeline.config import AppearanceConfig
from pipeline.pixel_sharding import (
    AXIS,
    ShardedPixels,
    batch_mean,
    parallel_fit_step,
    shard_pixels,
    single_device_mesh,
)
from pipeline.rasteriser import Raster
from pipeline.rays import camera_rays
from pipeline.spherical_gaussians import KEYS, NEAR_LOBES, lobe_mask, shade

ROBUST_SCALE = 0.2  # Barron's c


@dataclass(frozen=True)
class Pixels:
    corners: np.ndarray  # [N, 3] int32
    barycentric: np.ndarray  # [N, 3] float32
    dirs: np.ndarray  # [N, 3] float32
    near: np.ndarray  # [N] bool
    hit: np.ndarray  # [N] bool
    rgb: np.ndarray  # [N, 3] float32

    def __len__(self) -> int:
        return len(self.rgb)


def view_pixels(
    raster: Raster, camera: Camera, image: np.ndarray, faces: np.ndarray, near: np.ndarray
) -> Pixels:
    """One view's pixels: its raster, its photo [H, W, 3] in [0, 1], the mesh's faces and
    their `near` flags."""
    _, dirs = camera_rays(camera)
    face = raster.face_id.ravel()
    hit = face >= 0
    safe = np.where(hit, face, 0)
    return Pixels(
        corners=np.where(hit[:, None], faces[safe], 0).astype(np.int32),
        barycentric=raster.barycentric.reshape(-1, 3).astype(np.float32),
        dirs=dirs.reshape(-1, 3).astype(np.float32),
        near=near[safe] & hit,
        hit=hit,
        rgb=np.asarray(image, np.float32).reshape(-1, 3),
    )


def concatenate(parts: list[Pixels]) -> Pixels:
    return Pixels(
        *(np.concatenate([getattr(p, name) for p in parts]) for name in Pixels.__annotations__)
    )


# --- parameters and codes -----------------------------------------------------------------


def quantise(u: jnp.ndarray) -> jnp.ndarray:
    """`u` rounded to 8 bits in the forward pass (the exported byte / 255, to float32's last
    bit), identity in the backward pass."""
    return jnp.round(u * 255.0) / 255.0 + (u - jax.lax.stop_gradient(u))


def codes(params: dict, quantised: bool = True) -> dict:
    """The per-vertex codes in [0, 1] (and `clear` [3]) the parameters stand for."""
    out = {key: jax.nn.sigmoid(value) for key, value in params.items()}
    return {key: quantise(value) for key, value in out.items()} if quantised else out


def to_uint8(params: dict) -> dict:
    """The exported 8-bit codes: exactly what `codes(params)` renders."""
    return {
        key: np.round(np.asarray(jax.nn.sigmoid(value)) * 255.0).astype(np.uint8)
        for key, value in params.items()
    }


def _logit(u: np.ndarray) -> np.ndarray:
    u = np.clip(u, 1.0 / 512, 1.0 - 1.0 / 512)
    return np.log(u / (1.0 - u)).astype(np.float32)


def init_params(vertex_count: int, diffuse: np.ndarray, clear: np.ndarray, seed: int = 0) -> dict:
    """Initial logits: the diffuse colour [V, 3] and the clear colour [3] given (from the field
    and the photos), lobes with random means, no colour and middling sharpness."""
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(vertex_count, NEAR_LOBES, 3))
    means /= np.linalg.norm(means, axis=-1, keepdims=True)
    return {
        "diffuse": _logit(diffuse),
        "mean": _logit((means + 1.0) / 2.0),
        "colour": np.full((vertex_count, NEAR_LOBES, 3), _logit(np.array(0.01)), np.float32),
        "sharpness": np.full((vertex_count, NEAR_LOBES), 0.0, np.float32),  # u = 0.5
        "clear": _logit(clear),
    }


# --- rendering and the loss -----------------------------------------------------------------


def robust_loss(residual: jnp.ndarray, scale: float = ROBUST_SCALE) -> jnp.ndarray:
    """Barron's general loss at alpha = 0 (Cauchy / Lorentzian), elementwise."""
    return jnp.log(0.5 * jnp.square(residual / scale) + 1.0)


def render_params(params: dict, batch: dict) -> jnp.ndarray:
    """RGB [N, 3] of a batch of pixels (a dict of Pixels' fields) from the logits: the 8-bit
    codes, made only at the batch's face corners (sigmoid and rounding are per element, so the
    image is the one the whole mesh's codes give, and a step's cost grows with the batch, not
    the mesh), interpolated and shaded as the viewer does."""
    corners = batch["corners"]
    at_corners = codes({key: params[key][corners] for key in KEYS})  # [N, 3, ...]
    at_pixels = {
        key: jnp.einsum("nk,nk...->n...", batch["barycentric"], value)
        for key, value in at_corners.items()
    }
    rgb = shade(at_pixels, batch["dirs"], lobe_mask(batch["near"]))
    return jnp.where(batch["hit"][:, None], rgb, codes({"clear": params["clear"]})["clear"])


def loss_fn(params: dict, batch: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(robust loss, MSE) of a batch."""
    rgb = render_params(params, batch)
    residual = rgb - batch["rgb"]
    return jnp.mean(robust_loss(residual)), jnp.mean(jnp.square(residual))


def learning_rate(config: AppearanceConfig) -> optax.Schedule:
    def schedule(step):
        t = jnp.clip(step / config.steps, 0.0, 1.0)
        return jnp.exp((1 - t) * jnp.log(config.lr_init) + t * jnp.log(config.lr_final))

    return schedule


# --- the loop -----------------------------------------------------------------------------


@dataclass(frozen=True)
class FitProgress:
    step: int
    steps: int
    loss: float
    psnr: float  # of the batch, quantised codes
    pixels_per_s: float


@dataclass
class FitResult:
    params: dict
    history: list[FitProgress] = field(default_factory=list)
    seconds: float = 0.0


def fit_appearance(
    pixels: Pixels,
    initial: dict,
    config: AppearanceConfig,
    *,
    seed: int = 0,
    progress: Callable[[FitProgress], None] | None = None,
    mesh: Mesh | None = None,
) -> FitResult:
    """Optimise `initial` logits (init_params) against every pixel for `config.steps` steps,
    data-parallel over the devices of `mesh` (pixel_sharding.py; default: one device)."""
    mesh = mesh if mesh is not None else single_device_mesh()
    shards = shard_pixels({name: getattr(pixels, name) for name in Pixels.__annotations__}, mesh)
    params = data_parallel.replicate(jax.tree_util.tree_map(jnp.asarray, initial), mesh)
    update = vertex_update(config, len(initial["diffuse"]))
    step_fn = parallel_fit_step(update, mesh, config.batch_pixels)
    state = data_parallel.replicate(init_lazy_adam(params), mesh)
    return run_fit(step_fn, params, state, shards, config, seed, progress)


def run_fit(
    step_fn: Callable,
    params: dict,
    state,
    data: ShardedPixels,
    config: AppearanceConfig,
    seed: int,
    progress: Callable[[FitProgress], None] | None,
) -> FitResult:
    """The fitting loop every appearance model shares: `config.steps` calls of
    `step_fn(params, state, data, key) -> (params, state, loss, mse)`
    (pixel_sharding.parallel_fit_step), a report every `config.log_every` steps; the
    result's params as numpy arrays."""
    root = jax.random.PRNGKey(seed)
    result = FitResult(params)
    start = window = time.perf_counter()
    first = 0
    for step in range(config.steps):
        params, state, loss, mse = step_fn(params, state, data, jax.random.fold_in(root, step))
        done = step + 1
        if done % config.log_every == 0 or done == config.steps:
            rate = (done - first) * config.batch_pixels / max(time.perf_counter() - window, 1e-9)
            report = FitProgress(
                done, config.steps, float(loss), float(-10 * np.log10(max(mse, 1e-10))), rate
            )
            result.history.append(report)
            window, first = time.perf_counter(), done
            if progress:
                progress(report)
    result.params = jax.tree_util.tree_map(np.asarray, params)
    result.seconds = time.perf_counter() - start
    return result


# --- lazy Adam ------------------------------------------------------------------------------
# A step touches the vertices of its batch's faces only (at most 3 per pixel): Adam updates
# those rows, their moments and (decoupled) weight decay, and leaves the rest as they are, as
# TensorFlow's LazyAdam does. Dense Adam would read and write every vertex's 24 parameters and
# two moments on every step, a cost that grows with the mesh (about 80 ms a step for 1M
# vertices here) where this one grows with the batch. The difference: an untouched row's
# moments do not decay meanwhile.

B1, B2, EPS = 0.9, 0.999, 1e-8


def init_lazy_adam(params: dict) -> dict:
    def zeros():
        return jax.tree_util.tree_map(jnp.zeros_like, params)

    return {"m": zeros(), "v": zeros(), "step": jnp.zeros((), jnp.int32)}


def _adam(p, g, m, v, lr, t, weight_decay):
    m = B1 * m + (1 - B1) * g
    v = B2 * v + (1 - B2) * g * g
    m_hat, v_hat = m / (1 - B1**t), v / (1 - B2**t)
    return p - lr * (m_hat / (jnp.sqrt(v_hat) + EPS) + weight_decay * p), m, v


def vertex_update(config: AppearanceConfig, vertex_count: int) -> Callable:
    """One device's part of a step on its rows of the batch (pixel_sharding.py): the batch's
    vertices are gathered from every device's corners, so every replica updates the same
    rows by the same whole-batch gradient."""
    schedule = learning_rate(config)

    def update(params, state, batch):
        flat = batch["corners"].reshape(-1)
        every = jax.lax.all_gather(flat, AXIS, tiled=True)
        # The batch's vertices, padded with an out-of-range id (gathers clamp, scatters drop),
        # sorted, so a corner's place among them is a binary search.
        rows = jnp.unique(every, size=every.size, fill_value=vertex_count)
        local = jnp.searchsorted(rows, flat).astype(jnp.int32)
        sub = {key: params[key][rows] for key in KEYS} | {"clear": params["clear"]}
        local_batch = batch | {"corners": local.reshape(-1, 3)}

        (loss, mse), grads = jax.value_and_grad(loss_fn, has_aux=True)(sub, local_batch)
        loss, mse, grads = batch_mean((loss, mse, grads))
        t = state["step"] + 1
        lr = schedule(state["step"])
        new_params, new_m, new_v = dict(params), dict(state["m"]), dict(state["v"])
        for key in KEYS:
            p, m, v = _adam(
                sub[key], grads[key], state["m"][key][rows], state["v"][key][rows], lr, t,
                config.weight_decay,
            )  # fmt: skip
            new_params[key] = params[key].at[rows].set(p, mode="drop")
            new_m[key] = state["m"][key].at[rows].set(m, mode="drop")
            new_v[key] = state["v"][key].at[rows].set(v, mode="drop")
        p, m, v = _adam(
            params["clear"], grads["clear"], state["m"]["clear"], state["v"]["clear"], lr, t,
            config.weight_decay,
        )  # fmt: skip
        new_params["clear"], new_m["clear"], new_v["clear"] = p, m, v
        return new_params, {"m": new_m, "v": new_v, "step": t}, loss, mse

    return update

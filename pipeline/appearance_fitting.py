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
channel, averaged over a batch of pixels drawn uniformly from all views. Adam (decoupled weight
decay) with the learning rate decaying log-linearly from `lr_init` to `lr_final` (BakedSDF:
1e-3 -> 1e-4 -> 1e-5 over 150k steps, 1e-4 at the middle).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pipeline.cameras import Camera
from pipeline.config import AppearanceConfig
from pipeline.rasteriser import Raster
from pipeline.rays import camera_rays
from pipeline.spherical_gaussians import NEAR_LOBES, interpolate, lobe_mask, shade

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


def render(params_codes: dict, batch: dict) -> jnp.ndarray:
    """RGB [N, 3] of a batch of pixels (dict of Pixels' fields) from codes."""
    vertex_codes = {key: params_codes[key] for key in ("diffuse", "mean", "colour", "sharpness")}
    at_pixels = interpolate(vertex_codes, batch["corners"], batch["barycentric"])
    rgb = shade(at_pixels, batch["dirs"], lobe_mask(batch["near"]))
    return jnp.where(batch["hit"][:, None], rgb, params_codes["clear"])


def robust_loss(residual: jnp.ndarray, scale: float = ROBUST_SCALE) -> jnp.ndarray:
    """Barron's general loss at alpha = 0 (Cauchy / Lorentzian), elementwise."""
    return jnp.log(0.5 * jnp.square(residual / scale) + 1.0)


def loss_fn(params: dict, batch: dict) -> tuple[jnp.ndarray, jnp.ndarray]:
    """(robust loss, MSE) of a batch."""
    rgb = render(codes(params), batch)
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
) -> FitResult:
    """Optimise `initial` logits (init_params) against every pixel for `config.steps` steps."""
    optimizer = optax.adamw(learning_rate(config), weight_decay=config.weight_decay)
    data = {name: jnp.asarray(getattr(pixels, name)) for name in Pixels.__annotations__}
    params = jax.tree_util.tree_map(jnp.asarray, initial)
    state = optimizer.init(params)
    step_fn = _make_step(optimizer, config.batch_pixels, len(pixels))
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


def _make_step(optimizer, batch_pixels: int, count: int):
    def step(params, state, data, key):
        index = jax.random.randint(key, (batch_pixels,), 0, count)
        batch = {name: value[index] for name, value in data.items()}
        (loss, mse), grads = jax.value_and_grad(loss_fn, has_aux=True)(params, batch)
        updates, state = optimizer.update(grads, state, params)
        return optax.apply_updates(params, updates), state, loss, mse

    return jax.jit(step, donate_argnums=(0, 1))

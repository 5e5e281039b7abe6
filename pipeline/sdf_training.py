"""Training BakedSDF's field: losses, the jitted step, the loop, and image rendering.

Loss (methods.md): photometric L2 + `eikonal_weight` * E[(|grad f| - 1)^2] (on the final ray
samples and on random points of contracted space) + `interlevel_weight` * the proposal loss.
Adam (optax) with a linear warm-up then log-linear decay from `lr_init` to `lr_final`, and
global-norm gradient clipping. Deterministic under a seed: every random draw comes from
`fold_in(key, step)`, so a resumed run draws what the uninterrupted one would have.

The state is {"params", "opt_state", "step"}; `train_step(state, batch, key)` is a pure jitted
function of an explicit batch, so data parallelism (data_parallel.py) shards the batch and
nothing else changes.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from pipeline import data_parallel, stepfun
from pipeline.cameras import Camera
from pipeline.checkpoints import CheckpointSink, from_bytes, to_bytes
from pipeline.config import FieldConfig, HashGridConfig
from pipeline.hash_encoding import HashGridSpec
from pipeline.ray_batches import PixelSet, RayBatch, sample_batch
from pipeline.rays import camera_rays
from pipeline.sdf_field import SdfFieldSpec, annealed_beta, init_sdf_field, sdf_with_gradient
from pipeline.sdf_rendering import FieldSpecs, RenderSpec, proposal_anneal, render_rays


@dataclass(frozen=True)
class TrainProgress:
    """One progress report of the training loop."""

    step: int
    steps: int
    loss: float
    psnr: float  # of the training batch, dB
    rays_per_s: float
    beta: float


@dataclass
class TrainResult:
    params: dict
    specs: FieldSpecs
    history: list[TrainProgress] = field(default_factory=list)
    seconds: float = 0.0
    resumed_from: int = 0


def grid_spec(config: HashGridConfig) -> HashGridSpec:
    return HashGridSpec(
        levels=config.levels,
        log2_table_size=config.log2_table_size,
        features=config.features,
        min_resolution=config.min_resolution,
        max_resolution=config.max_resolution,
    )


def build_specs(config: FieldConfig, background: tuple[float, float, float] | None) -> FieldSpecs:
    """Static specs of the field, its proposal levels and the sampling."""
    # A masked scene (a background colour) is one object; an unbounded one also has a far dome.
    shell = None if background is not None else config.init_shell_radius
    main = SdfFieldSpec(
        grid_spec(config.grid),
        config.hidden,
        config.depth,
        config.bottleneck,
        sphere_radius=config.init_radius,
        shell_radius=shell,
    )
    proposal = SdfFieldSpec(
        grid_spec(config.proposal_grid),
        hidden=32,
        depth=1,
        colour=False,
        sphere_radius=config.init_radius,
        shell_radius=shell,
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


def learning_rate(config: FieldConfig) -> optax.Schedule:
    """Linear warm-up to lr_init, then log-linear decay to lr_final at the last step."""

    def schedule(step):
        warm = jnp.clip(step / max(config.warmup_steps, 1), 0.0, 1.0)
        t = jnp.clip(step / config.steps, 0.0, 1.0)
        decayed = jnp.exp((1 - t) * jnp.log(config.lr_init) + t * jnp.log(config.lr_final))
        return decayed * warm

    return schedule


def make_optimizer(config: FieldConfig) -> optax.GradientTransformation:
    return optax.chain(
        optax.clip_by_global_norm(config.grad_clip),
        optax.adam(learning_rate(config), b1=0.9, b2=0.99, eps=config.adam_eps),
    )


def betas_at(config: FieldConfig, progress) -> tuple:
    return tuple(annealed_beta(progress, config.beta_0, b1) for b1 in config.beta_1)


def loss_fn(params, specs: FieldSpecs, config: FieldConfig, batch: RayBatch, key, progress):
    """Scalar loss and a dict of its parts."""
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
        points = jax.random.uniform(k_points, (config.eikonal_points, 3), minval=-2.0, maxval=2.0)
        grads = jnp.concatenate([grads, sdf_with_gradient(params["field"], specs.field, points)[2]])
    eikonal = jnp.mean((jnp.linalg.norm(grads, axis=-1) - 1.0) ** 2)
    interlevel = stepfun.interlevel_loss(
        out["s_final"], out["w_final"], out["s_props"], out["w_props"]
    )
    loss = mse + config.eikonal_weight * eikonal + config.interlevel_weight * interlevel
    return loss, {"mse": mse, "eikonal": eikonal, "interlevel": interlevel}


def make_train_step(specs: FieldSpecs, config: FieldConfig, optimizer, mesh=None) -> Callable:
    """A jitted `step(state, batch, key) -> (state, metrics)`.

    With a `mesh` (data_parallel.py) the batch is split over its devices and the state and
    metrics are replicated; without one, everything is on the default device.
    """

    def step(state, batch: RayBatch, key):
        progress = state["step"] / config.steps
        grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
        (loss, parts), grads = grad_fn(state["params"], specs, config, batch, key, progress)
        updates, opt_state = optimizer.update(grads, state["opt_state"], state["params"])
        params = optax.apply_updates(state["params"], updates)
        new_state = {"params": params, "opt_state": opt_state, "step": state["step"] + 1}
        return new_state, {"loss": loss, **parts}

    if mesh is None:
        return jax.jit(step, donate_argnums=0)
    rep, rows = data_parallel.replicated(mesh), data_parallel.batch_sharding(mesh)
    return jax.jit(step, donate_argnums=0, in_shardings=(rep, rows, rep), out_shardings=(rep, rep))


def init_state(key, specs: FieldSpecs, optimizer) -> dict:
    params = init_params(key, specs)
    return {"params": params, "opt_state": optimizer.init(params), "step": jnp.zeros((), jnp.int32)}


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
) -> TrainResult:
    """Train on `pixels` for `config.steps` steps, resuming from `checkpoints` if it has one.

    `stop_after` ends the loop early after that many steps of this call (tests use it to
    simulate a killed run); the schedule still spans `config.steps`. With a `mesh`, the batch
    is split over its devices (and over processes: each samples its share of the rays from its
    own `pixels` under its own key).
    """
    specs = build_specs(config, background)
    optimizer = make_optimizer(config)
    root = jax.random.PRNGKey(seed)
    state = init_state(root, specs, optimizer)
    resumed = 0
    if checkpoints is not None and (latest := checkpoints.latest()) is not None:
        resumed, state = from_bytes(state, latest[1])
    state = _place_state(state, mesh)
    step_fn = make_train_step(specs, config, optimizer, mesh)
    sample = _batch_sampler(pixels, config.batch_rays, mesh)
    result = TrainResult(state["params"], specs, resumed_from=resumed)
    start = window_start = time.perf_counter()
    window_first = resumed  # the step the current reporting window started from
    last = min(config.steps, resumed + stop_after) if stop_after else config.steps
    for step in range(resumed, last):
        key = jax.random.fold_in(root, step)
        batch = sample(jax.random.fold_in(key, 0))
        state, metrics = step_fn(state, batch, jax.random.fold_in(key, 1))
        done = step + 1
        if done % config.log_every == 0 or done == last:
            seconds = time.perf_counter() - window_start
            report = _report(metrics, done, config, (done - window_first) / max(seconds, 1e-9))
            result.history.append(report)
            window_start, window_first = time.perf_counter(), done
            if progress:
                progress(report)
        save_now = done % config.checkpoint_every == 0 or done == last
        if checkpoints is not None and save_now and jax.process_index() == 0:
            checkpoints.save(done, to_bytes(state, done))
    result.params = state["params"]
    result.seconds = time.perf_counter() - start
    return result


def _place_state(state, mesh):
    if mesh is None:
        return jax.tree_util.tree_map(jnp.asarray, state)
    return data_parallel.replicate(state, mesh)


def _batch_sampler(pixels: PixelSet, batch_rays: int, mesh) -> Callable:
    """`key -> RayBatch`: the whole batch, or with a mesh this process's share of it."""
    sample = jax.jit(sample_batch, static_argnums=2)
    if mesh is None:
        return lambda key: sample(key, pixels, batch_rays)
    processes = jax.process_count()
    if batch_rays % mesh.devices.size:
        raise ValueError(f"batch_rays {batch_rays} must divide over {mesh.devices.size} devices")
    local = batch_rays // processes

    def sample_share(key):
        own = sample(jax.random.fold_in(key, jax.process_index()), pixels, local)
        return data_parallel.global_batch(jax.device_get(own), mesh)

    return sample_share


def _report(metrics, done: int, config: FieldConfig, steps_per_s: float) -> TrainProgress:
    metrics = jax.tree_util.tree_map(data_parallel.host_value, metrics)
    return TrainProgress(
        step=done,
        steps=config.steps,
        loss=float(metrics["loss"]),
        psnr=float(-10 * np.log10(max(float(metrics["mse"]), 1e-10))),
        rays_per_s=steps_per_s * config.batch_rays,
        beta=float(annealed_beta(done / config.steps, config.beta_0, config.beta_1[-1])),
    )


def render_image(params, specs: FieldSpecs, config: FieldConfig, camera: Camera) -> dict:
    """Render one camera at the end-of-training beta: rgb, depth, acc, normal as [H, W, ...]."""
    origins, dirs = camera_rays(camera)
    flat_o = jnp.asarray(origins.reshape(-1, 3), jnp.float32)
    flat_d = jnp.asarray(dirs.reshape(-1, 3), jnp.float32)
    betas = betas_at(config, 1.0)
    render = jax.jit(lambda o, d: _image_outputs(render_rays(params, specs, o, d, betas)))
    chunk = config.render_chunk
    pieces = []
    for begin in range(0, flat_o.shape[0], chunk):
        o, d = flat_o[begin : begin + chunk], flat_d[begin : begin + chunk]
        pad = chunk - o.shape[0]  # a fixed chunk shape compiles once
        out = render(
            jnp.pad(o, ((0, pad), (0, 0))), jnp.pad(d, ((0, pad), (0, 0)), constant_values=1.0)
        )
        pieces.append(jax.tree_util.tree_map(lambda a, n=o.shape[0]: np.asarray(a[:n]), out))
    merged = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    shape = (camera.height, camera.width)
    return {k: v.reshape(*shape, *v.shape[1:]) for k, v in merged.items()}


def _image_outputs(out: dict) -> dict:
    return {"rgb": out["rgb"], "depth": out["depth"], "acc": out["acc"], "normal": out["normal"]}


def psnr(image: np.ndarray, target: np.ndarray) -> float:
    mse = float(np.mean((np.clip(image, 0, 1) - target) ** 2))
    return float(-10 * np.log10(max(mse, 1e-10)))

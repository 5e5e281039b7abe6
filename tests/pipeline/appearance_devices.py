"""Run with two XLA CPU devices (`--xla_force_host_platform_device_count=2`, set by
test_appearance_data_parallel.py): each appearance fit's update (per-vertex, hash grid, volume
textures) on the same batches over one device and over two, and a whole fit on each; prints a
JSON report."""

import json

import jax
import numpy as np

from pipeline import appearance_fitting as af
from pipeline import texture_fitting as tf
from pipeline import vertex_hash_grid as vh
from pipeline import volume_textures as vt
from pipeline.config import HashGridConfig
from pipeline.data_parallel import data_mesh, replicate
from pipeline.field_training import grid_spec
from pipeline.pixel_sharding import SPLIT, parallel_update
from tests.pipeline.test_texture_fitting import CONFIG as TEXTURE_CONFIG
from tests.pipeline.test_texture_fitting import albedo, scene_pixels, sphere_scene

# The texture tests' settings, with weight decay (every fit's update applies it).
CONFIG = TEXTURE_CONFIG.model_copy(update={"batch_pixels": 2048, "weight_decay": 0.1})


def batches(pixels: af.Pixels, count: int, size: int) -> list[dict]:
    rng = np.random.default_rng(0)
    rows = [rng.integers(0, len(pixels), size) for _ in range(count)]
    return [{k: getattr(pixels, k)[r] for k in af.Pixels.__annotations__} for r in rows]


def run_updates(update, params, state, parts: list[dict], mesh) -> tuple:
    """`update` over the batches in turn on `mesh`; the final params and optimiser state (its
    moments show the gradients' scale, which Adam's steps alone would hide) on the host, and
    the losses."""
    step = parallel_update(update, mesh)
    params, state = replicate(params, mesh), replicate(state, mesh)
    split = jax.sharding.NamedSharding(mesh, SPLIT)
    losses = []
    for batch in parts:
        params, state, loss, _ = step(params, state, jax.device_put(batch, split))
        losses.append(float(loss))
    return jax.tree_util.tree_map(np.asarray, (params, state)), losses


def max_difference(a: dict, b: dict) -> float:
    """The largest difference of two pytrees, relative to the largest magnitude of each leaf."""
    pairs = zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True)
    return max(
        float(np.max(np.abs(x - y)) / max(np.max(np.abs(x)), 1e-30))
        for x, y in pairs
        if np.size(x) and np.issubdtype(np.asarray(x).dtype, np.floating)
    )


def main() -> None:
    one, two = data_mesh(jax.devices()[:1]), data_mesh(jax.devices()[:2])
    vertices, faces, cameras = sphere_scene()
    pixels = scene_pixels(vertices, faces, cameras)
    parts = batches(pixels, 3, 512)
    report = {"devices": jax.device_count()}

    initial = af.init_params(len(vertices), albedo(vertices), np.full(3, 0.5), seed=0)
    update = af.vertex_update(CONFIG, len(vertices))
    state = af.init_lazy_adam(initial)
    a, loss_a = run_updates(update, initial, state, parts, one)
    b, loss_b = run_updates(update, initial, state, parts, two)
    moved = max_difference(a[0], initial)
    report["vertex"] = {"difference": max_difference(a, b), "moved": moved}
    report["vertex"]["losses"] = [loss_a, loss_b]

    spec = grid_spec(HashGridConfig(levels=4, log2_table_size=12, max_resolution=64))
    initial = vh.init_params(jax.random.PRNGKey(0), spec, 16, albedo(vertices), np.full(3, 0.5))
    tx = vh.optimiser(CONFIG)
    state = {"opt": tx.init(initial), "positions": vh.grid_points(vertices)}
    update = vh.hash_update(CONFIG, spec, tx)
    a, loss_a = run_updates(update, initial, state, parts, one)
    b, loss_b = run_updates(update, initial, state, parts, two)
    report["hash_grid"] = {
        "difference": max_difference(a, b),
        "moved": max_difference(a[0], initial),
        "losses": [loss_a, loss_b],
    }

    data = tf.pixel_data(pixels, vertices)
    rng = np.random.default_rng(1)
    texture_parts = [{k: v[rows] for k, v in data.items()} for rows in
                     (rng.integers(0, len(pixels), 512) for _ in range(3))]  # fmt: skip
    initial = vt.init_params(32, 16, vertices, albedo(vertices), np.full(3, 0.5))
    tx, update = tf.texture_update(CONFIG)
    a, loss_a = run_updates(update, initial, tx.init(initial), texture_parts, one)
    b, loss_b = run_updates(update, initial, tx.init(initial), texture_parts, two)
    report["triplane"] = {
        "difference": max_difference(a, b),
        "moved": max_difference(a[0], initial),
        "losses": [loss_a, loss_b],
    }

    initial = af.init_params(len(vertices), np.full((len(vertices), 3), 0.5), np.full(3, 0.5))
    fits = {}
    for name, mesh in (("one", one), ("two", two)):
        result = af.fit_appearance(pixels, initial, CONFIG, mesh=mesh)
        fits[name] = result.history[-1].psnr
    report["fit_psnr"] = fits
    print("REPORT " + json.dumps(report))


if __name__ == "__main__":
    main()

"""BakedSDF's visibility mask: the grid cells some training ray puts weight in.

A cell survives if some training ray's final-level sample interval that passes through it has
a volume-rendering weight above the threshold (0.005 in the paper). Each interval with such a
weight is sampled at `subsamples` evenly spaced points (bin midpoints alone would skip cells an
interval spans); their cells, in the grid's index space (block_grid.py), are the mask.
Rays are rendered deterministically at the end-of-training betas.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.config import FieldConfig
from pipeline.contraction import contract
from pipeline.ray_spacing import s_to_t
from pipeline.sdf_rendering import FieldSpecs, render_rays
from pipeline.sdf_training import betas_at


@partial(jax.jit, static_argnums=(1, 5, 6))
def _seen_points(params, specs: FieldSpecs, origins, dirs, betas, subsamples: int, threshold):
    """Contracted points [R, n * subsamples, 3] of the intervals and whether each is seen."""
    out = render_rays(params, specs, origins, dirs, betas)
    t = s_to_t(out["s_final"], specs.render.near, specs.render.far)
    fractions = (jnp.arange(subsamples) + 0.5) / subsamples
    t_points = t[..., :-1, None] + (t[..., 1:, None] - t[..., :-1, None]) * fractions
    x = origins[:, None, None, :] + t_points[..., None] * dirs[:, None, None, :]
    seen = jnp.broadcast_to(out["w_final"][..., None] > threshold, t_points.shape)
    n = t_points.shape[1] * subsamples
    return contract(x, xp=jnp).reshape(-1, n, 3), seen.reshape(-1, n)


def visible_cells(
    params: dict,
    specs: FieldSpecs,
    config: FieldConfig,
    origins: np.ndarray,
    dirs: np.ndarray,
    grid: BlockGrid,
    threshold: float = 0.005,
    subsamples: int = 4,
    progress: Callable[[int, int], None] | None = None,
) -> np.ndarray:
    """The cells the rays [N, 3] see, [k, 3] int64, unique."""
    origins = np.asarray(origins, np.float32).reshape(-1, 3)
    dirs = np.asarray(dirs, np.float32).reshape(-1, 3)
    betas = betas_at(config, 1.0)
    chunk = config.render_chunk
    found = []
    for begin in range(0, len(origins), chunk):
        o, d = origins[begin : begin + chunk], dirs[begin : begin + chunk]
        pad = chunk - len(o)
        o = np.pad(o, ((0, pad), (0, 0)))
        d = np.pad(d, ((0, pad), (0, 0)), constant_values=1.0)
        z, seen = _seen_points(params, specs, o, d, betas, subsamples, threshold)
        z, seen = np.asarray(z)[: chunk - pad], np.asarray(seen)[: chunk - pad]
        found.append(np.unique(cells_of(z[seen], grid), axis=0))
        if progress is not None:
            progress(min(begin + chunk, len(origins)), len(origins))
    if not found:
        return np.zeros((0, 3), np.int64)
    return np.unique(np.concatenate(found), axis=0)


def cells_of(z: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """The cell holding each contracted point [n, 3], [n, 3] int64 (clipped into the grid)."""
    index = np.floor((np.asarray(z, np.float64) - grid.lo) / grid.voxel).astype(np.int64)
    return np.clip(index, 0, grid.resolution - 2)

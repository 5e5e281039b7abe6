"""The grid stage (BakedSDF): the trained field -> `grid/`.

Renders the training views once (every `mesh.visibility_stride`-th pixel) for the visibility
mask, then evaluates f on every block of the R^3 grid (contracted space, [-2, 2]^3) that the
surface can reach, block-sparse, as Ray tasks (workers/sdf_baking.py). Writes:
  grid/grid.json          resolution, block_cells, lo, hi, level, {block name: values key}
  grid/visibility.npy     the seen cells, [k, 3] int32 grid cell indices
  grid/values/batch_*.npz f at each evaluated block's points, one array per block
Figures: resolution, blocks_total, blocks_evaluated, points_evaluated (and the share of R^3),
visible_cells, tasks.
"""

from __future__ import annotations

import io
import tempfile
from pathlib import Path

import jax
import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.checkpoints import from_bytes
from pipeline.config import ReconstructionConfig
from pipeline.sdf_grid import FieldSdf
from pipeline.sdf_training import build_specs, init_params
from workers.artifact_store import ArtifactStore
from workers.sdf_baking import block_name, evaluate_on_ray, visibility_on_ray
from workers.stage_manifest import job_key
from workers.stages.base import SUBTASKS
from workers.stages.field import load_job_dataset

FOLDER = "grid"
VISIBILITY_SHARE = 0.5  # of the stage's progress bar


def load_trained_field(store: ArtifactStore, job_id: str, config: ReconstructionConfig):
    """(params, specs, field.json) of the job's trained field."""
    description = store.get_json(job_key(job_id, "field/field.json"))
    background = description["background"]
    specs = build_specs(config.field, None if background is None else tuple(background))
    template = init_params(jax.random.PRNGKey(0), specs)
    _, params = from_bytes(template, store.get_bytes(job_key(job_id, "field/params.npz")))
    return params, specs, description


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    params, specs, _ = load_trained_field(store, job_id, config)
    with tempfile.TemporaryDirectory(prefix="kiln-grid-") as tmp:
        dataset, _ = load_job_dataset(store, job_id, config, Path(tmp))
    cameras = [dataset.cameras[i] for i in dataset.train]
    mesh = config.mesh
    grid = BlockGrid(mesh.resolution, mesh.block_cells)

    progress(0.0, f"visibility: rendering {len(cameras)} training views")
    cells, seen_figures = visibility_on_ray(
        params,
        specs,
        config.field,
        cameras,
        grid,
        mesh,
        progress=lambda d, t: progress(VISIBILITY_SHARE * d / t, f"visibility: {d}/{t} tasks"),
    )
    buffer = io.BytesIO()
    np.save(buffer, cells.astype(np.int32))
    store.put_bytes(job_key(job_id, f"{FOLDER}/visibility.npy"), buffer.getvalue())

    progress(VISIBILITY_SHARE, f"evaluating f on the {mesh.resolution}^3 grid")
    index, value_figures = evaluate_on_ray(
        FieldSdf(params["field"], specs.field),
        grid,
        mesh,
        store.url,
        job_key(job_id, f"{FOLDER}/values/"),
        progress=lambda d, t: progress(
            VISIBILITY_SHARE + (1 - VISIBILITY_SHARE) * d / t, f"grid: {d}/{t} block batches"
        ),
    )
    prefix = job_key(job_id, "")
    store.put_json(
        job_key(job_id, f"{FOLDER}/grid.json"),
        {
            "resolution": grid.resolution,
            "block_cells": grid.block_cells,
            "lo": grid.lo,
            "hi": grid.hi,
            "level": mesh.iso_level,
            "values": {block_name(b): key.removeprefix(prefix) for b, key in sorted(index.items())},
        },
    )
    return {
        "resolution": grid.resolution,
        "blocks_total": grid.num_blocks,
        "blocks_evaluated": len(index),
        "points_evaluated": value_figures.points_evaluated,
        "points_share_of_dense": value_figures.points_evaluated / grid.resolution**3,
        "visible_cells": int(len(cells)),
        SUBTASKS: seen_figures.subtasks(value_figures),
        "note": f"{len(index)}/{grid.num_blocks} blocks, {len(cells):,} seen cells",
    }

"""The mesh stage (BakedSDF): `grid/` -> `mesh/`.

Marching cubes at the iso-value on the seen cells of every evaluated block (every cell, with
`mesh.visibility_mask=false`: the ablation), then region growing
(pipeline/region_growing.py) to close the holes the visibility mask leaves, each iteration
re-meshing only the blocks whose mask grew (Ray tasks, workers/sdf_baking.StoreMesher). The
blocks' meshes are welded (pipeline/block_marching_cubes.py) and mapped back to the scene's
normalised coordinates (inverse contraction). Writes:
  mesh/mesh.npz   vertices [n, 3] float32 (normalised scene coordinates), faces [m, 3] int32
  mesh/mesh.ply   the same, binary PLY (for MeshLab, Blender)
Figures: vertices, faces, seen_cells, cells_after_growing, growing_iterations, blocks_meshed,
watertight.
"""

from __future__ import annotations

import io

import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import weld_blocks
from pipeline.config import ReconstructionConfig
from pipeline.contraction import uncontract
from pipeline.region_growing import cell_shape, cells_to_masks, grow_regions
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import put_mesh
from workers.sdf_baking import StoreMesher, parse_block_name
from workers.stage_manifest import job_key
from workers.stages.base import SUBTASKS

FOLDER = "mesh"


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    description = store.get_json(job_key(job_id, "grid/grid.json"))
    grid = BlockGrid(
        description["resolution"], description["block_cells"], description["lo"], description["hi"]
    )
    index = {
        parse_block_name(name): job_key(job_id, key) for name, key in description["values"].items()
    }
    with io.BytesIO(store.get_bytes(job_key(job_id, "grid/visibility.npy"))) as f:
        cells = np.load(f)
    mesher = StoreMesher(grid, store.url, index, description["level"])
    iterations = config.mesh.region_growing_iterations
    if config.mesh.visibility_mask:
        masks = cells_to_masks(cells, grid)
    else:  # the ablation: every cell of every block the grid stage evaluated
        masks = {block: np.ones(cell_shape(grid, block), bool) for block in index}
    progress(0.0, f"marching cubes on {sum(int(m.sum()) for m in masks.values()):,} cells")
    meshes, masks, growth = grow_regions(
        masks,
        mesher,
        grid,
        iterations,
        progress=lambda d, t: progress(0.9 * d / max(t, 1), f"region growing {d}/{t}"),
    )
    vertices, faces = weld_blocks(meshes[b] for b in sorted(meshes))  # the same every run
    points = uncontract(grid.coords(vertices)).astype(np.float32)
    mesh = put_mesh(store, job_id, FOLDER, points, faces)
    progress(1.0, f"{len(points):,} vertices, {len(faces):,} faces")
    return {
        "vertices": int(len(points)),
        "faces": int(len(faces)),
        "seen_cells": growth.cells_initial,
        "cells_after_growing": growth.cells_final,
        "growing_iterations": growth.iterations,
        "blocks_meshed": growth.blocks_remeshed,
        "watertight": bool(len(faces)) and bool(mesh.is_watertight),
        SUBTASKS: mesher.figures.subtasks(),
        "note": f"{len(faces):,} faces, {growth.iterations} growing iterations",
    }

"""The mesh stage (BOG): `grid/` depth maps -> `mesh/`, by volumetric fusion (BOG 4).

The training views' surface depth maps are fused into a truncated signed distance on an
R^3 grid (`fusion.resolution`) in contracted space, block-sparse: Curless and Levoy's weighted
running average in a band of `fusion.truncation_voxels` voxels, free-space carving of voxels
enough views see through (pipeline/volumetric_fusion.py), sharded over blocks as Ray tasks
(workers/bog_fusion.py). Marching cubes extracts the zero level set over the observed voxels
(unobserved ones make no surface), mapped back to the scene's normalised coordinates. Voxels
that only a few views reached, the opacity grid's floaters, are carved or outvoted here.
Writes:
  mesh/mesh.npz   vertices [n, 3] float32 (normalised scene coordinates), faces [m, 3] int32
  mesh/mesh.ply   the same, binary PLY
Pixels whose truncation band is too wide for the grid's blocks (far surfaces seen at low
resolution: fusion_blocks.coarse_pixels) carry no detail at this resolution and are left out
(unknown, no vote). Figures: resolution, blocks_total, blocks_allocated, voxels_observed,
voxels_carved, coarse_pixels, vertices, faces, watertight, fuse_s, extract_s.
"""

from __future__ import annotations

import time

import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.config import ReconstructionConfig
from pipeline.fusion_blocks import coarse_pixels
from pipeline.volumetric_fusion import FusionParams, carved, extract_mesh
from workers.artifact_store import ArtifactStore
from workers.bog_fusion import fuse_on_ray
from workers.mesh_artifacts import put_mesh
from workers.stages.base import SUBTASKS
from workers.stages.surface_depths import load_depths

FOLDER = "mesh"
FUSE_SHARE = 0.8  # of the stage's progress bar


def fusion_params(config: ReconstructionConfig) -> FusionParams:
    settings = config.fusion
    return FusionParams(
        truncation_voxels=settings.truncation_voxels,
        weighting=settings.weighting,
        carve_fraction=settings.carve_fraction,
        carve_min_views=settings.carve_min_views,
    )


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    depths, cameras, _ = load_depths(store, job_id)
    settings = config.fusion
    grid = BlockGrid(settings.resolution, settings.block_cells)
    params = fusion_params(config)
    truncation = params.truncation_voxels * grid.voxel
    coarse = [coarse_pixels(d, c, grid, truncation) for d, c in zip(depths, cameras, strict=True)]
    depths = [np.where(mask, 0.0, d) for d, mask in zip(depths, coarse, strict=True)]
    progress(0.0, f"fusing {len(depths)} depth maps into a {grid.resolution}^3 grid")
    start = time.perf_counter()
    volume, figures = fuse_on_ray(
        depths,
        cameras,
        grid,
        params,
        progress=lambda d, t: progress(FUSE_SHARE * d / t, f"fusion: {d}/{t} block batches"),
    )
    fuse_s = time.perf_counter() - start
    progress(FUSE_SHARE, f"marching cubes over {len(volume.blocks):,} blocks")
    start = time.perf_counter()
    vertices, faces = extract_mesh(volume, params)
    extract_s = time.perf_counter() - start
    mesh = put_mesh(store, job_id, FOLDER, vertices.astype(np.float32), faces)
    progress(1.0, f"{len(vertices):,} vertices, {len(faces):,} faces")
    return {
        "resolution": grid.resolution,
        "blocks_total": grid.num_blocks,
        "blocks_allocated": int(len(volume.blocks)),
        "voxels_observed": int((volume.weight > 0).sum()),
        "voxels_carved": int(carved(volume, params).sum()),
        "coarse_pixels": int(sum(int(m.sum()) for m in coarse)),
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "watertight": bool(len(faces)) and bool(mesh.is_watertight),
        "fuse_s": round(fuse_s, 3),
        "extract_s": round(extract_s, 3),
        SUBTASKS: figures.subtasks(),
        "note": f"{len(faces):,} faces from {len(depths)} fused views",
    }

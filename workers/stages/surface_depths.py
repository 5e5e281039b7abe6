"""The grid stage (BOG): the trained opacity grid -> `grid/`, each training view's surface.

Renders every training view's surface depth map from the opacity grid (where each pixel-centre
ray's accumulated opacity passes `fusion.surface_opacity`, 1/2: on a binary grid its first
opaque voxel; pipeline/opacity_depth.py),
`fusion.views_per_task` views per Ray task (workers/bog_fusion.py). Only the voxels the
training rays reach are evaluated: this is the grid as the photos constrain it, which the mesh
stage fuses. Writes:
  grid/depths.npz   one [H, W] float32 z-depth per view (`view_<n>`, world units; +inf: the
                    ray's opacity never passed 1/2)
  grid/grid.json    the views: their names and cameras (normalised scene coordinates)
Figures: views, rays, surface_share (of the rays, those that met an opaque voxel), tasks.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from pipeline.cameras import Camera
from pipeline.config import ReconstructionConfig
from workers.artifact_store import ArtifactStore
from workers.bog_fusion import depths_on_ray
from workers.stage_manifest import job_key
from workers.stages.base import SUBTASKS
from workers.stages.field import load_job_dataset
from workers.stages.opacity_field import load_opacity_field

FOLDER = "grid"


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    params, frozen, specs, _ = load_opacity_field(store, job_id, config)
    with tempfile.TemporaryDirectory(prefix="kiln-depths-") as tmp:
        dataset, _ = load_job_dataset(store, job_id, config, Path(tmp))
    cameras = [dataset.cameras[i] for i in dataset.train]
    names = [dataset.names[i] for i in dataset.train]
    settings = config.fusion
    progress(0.0, f"rendering the surface of {len(cameras)} training views")
    depths, figures = depths_on_ray(
        params,
        frozen,
        specs,
        cameras,
        settings.surface_opacity,
        settings.views_per_task,
        config.opacity_field.render_chunk,
        progress=lambda d, t: progress(d / t, f"surface depths: {d}/{t} tasks"),
    )
    store.put_arrays(
        job_key(job_id, f"{FOLDER}/depths.npz"),
        **{f"view_{k:05d}": depth for k, depth in enumerate(depths)},
    )
    store.put_json(
        job_key(job_id, f"{FOLDER}/grid.json"),
        {"views": [c.to_dict(n) for c, n in zip(cameras, names, strict=True)]},
    )
    rays = sum(d.size for d in depths)
    surface = sum(int(np.isfinite(d).sum()) for d in depths)
    return {
        "views": len(depths),
        "rays": rays,
        "surface_share": surface / rays if rays else 0.0,
        SUBTASKS: figures.subtasks(),
        "note": f"{len(depths)} depth maps, {surface / max(rays, 1):.0%} of rays on a surface",
    }


def load_depths(
    store: ArtifactStore, job_id: str
) -> tuple[list[np.ndarray], list[Camera], list[str]]:
    """(depth maps, cameras, view names) the grid stage wrote, in view order."""
    views = store.get_json(job_key(job_id, f"{FOLDER}/grid.json"))["views"]
    arrays = store.get_arrays(job_key(job_id, f"{FOLDER}/depths.npz"))
    depths = [arrays[f"view_{k:05d}"] for k in range(len(views))]
    return depths, [Camera.from_dict(v) for v in views], [v["name"] for v in views]

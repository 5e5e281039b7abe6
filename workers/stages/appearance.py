"""The appearance stage (BakedSDF): `simplify/` + the field + the photos -> `appearance/`.

Rasterises every training view on Ray (workers/rasterisation.py), starts each vertex's diffuse
colour at the field's colour seen head on (pipeline/field_colour.py) and the clear colour at
the masked scene's background (else the mean of the pixels that hit nothing), then fits the
per-vertex spherical Gaussians with 8-bit quantisation in the loop
(pipeline/appearance_fitting.py). Writes:
  appearance/codes.npz   uint8 diffuse [V, 3], mean [V, 3, 3], colour [V, 3, 3], sharpness
                         [V, 3], clear [3]; bool near [F]: what the export stage encodes
  appearance/params.npz  the fitted logits (float32), for the unquantised evaluation row
  appearance/fit.json    the loss / PSNR history
  appearance/cameras.json  the training cameras (normalised scene coordinates, by photo name):
                         the viewer's "jump to a training camera" list
Figures: vertices, faces, near_share, pixels, steps, train_psnr, pixels_per_s, fit_s.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np

from pipeline.appearance_fitting import (
    FitProgress,
    concatenate,
    fit_appearance,
    init_params,
    to_uint8,
    view_pixels,
)
from pipeline.config import ReconstructionConfig
from pipeline.field_colour import head_on_colour
from pipeline.spherical_gaussians import near_faces
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh
from workers.rasterisation import rasterise_on_ray, whole_raster
from workers.stage_manifest import job_key
from workers.stages.base import SUBTASKS
from workers.stages.field import load_job_dataset
from workers.stages.grid import load_trained_field

FOLDER = "appearance"
RASTER_SHARE = 0.1  # of the stage's progress bar


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    vertices, faces = get_mesh(store, job_id, "simplify")
    params, specs, description = load_trained_field(store, job_id, config)
    with tempfile.TemporaryDirectory(prefix="kiln-appearance-") as tmp:
        dataset, _ = load_job_dataset(store, job_id, config, Path(tmp))
    images, cameras = dataset.subset(dataset.train)
    near = near_faces(vertices, faces)

    progress(0.0, f"rasterising {len(cameras)} training views")
    rasters, rasterising = rasterise_on_ray(
        vertices,
        faces,
        cameras,
        reduce=whole_raster,
        progress=lambda d, t: progress(RASTER_SHARE * d / t, f"rasterised {d}/{t} views"),
    )
    views = zip(rasters, cameras, images, strict=True)
    pixels = concatenate([view_pixels(r, c, i, faces, near) for r, c, i in views])
    del rasters
    background = description["background"]
    missed = pixels.rgb[~pixels.hit]
    if background is not None:
        clear = np.asarray(background, np.float32)
    else:
        clear = missed.mean(axis=0) if len(missed) else np.full(3, 0.5, np.float32)
    diffuse = head_on_colour(params, specs, vertices)
    initial = init_params(len(vertices), diffuse, clear, config.seed)

    settings = config.appearance

    def report(p: FitProgress) -> None:
        fraction = RASTER_SHARE + (1 - RASTER_SHARE) * p.step / p.steps
        progress(fraction, f"step {p.step}/{p.steps}  psnr {p.psnr:.1f} dB")

    result = fit_appearance(pixels, initial, settings, seed=config.seed, progress=report)
    codes = to_uint8(result.params)
    store.put_arrays(job_key(job_id, f"{FOLDER}/codes.npz"), near=near, **codes)
    store.put_arrays(job_key(job_id, f"{FOLDER}/params.npz"), **result.params)
    history = [vars(h) for h in result.history]
    store.put_json(job_key(job_id, f"{FOLDER}/fit.json"), {"history": history})
    names = [dataset.names[i] for i in dataset.train]
    store.put_json(
        job_key(job_id, f"{FOLDER}/cameras.json"),
        {"cameras": [c.to_dict(n) for c, n in zip(cameras, names, strict=True)]},
    )
    last = result.history[-1]
    return {
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "near_share": float(near.mean()) if len(near) else 0.0,
        "pixels": int(len(pixels)),
        "steps": settings.steps,
        "train_psnr": round(last.psnr, 2),
        "pixels_per_s": round(last.pixels_per_s),
        "fit_s": round(result.seconds, 2),
        SUBTASKS: rasterising.subtasks(),
        "note": f"{settings.steps} steps, train PSNR {last.psnr:.1f} dB",
    }

"""The appearance stage: `simplify/` + the field + the photos -> `appearance/`.

Rasterises every training view on Ray (workers/rasterisation.py), takes the clear colour from
the masked scene's background (else the mean of the pixels that hit nothing), and fits the
job's appearance model (`ReconstructionConfig.appearance_model`) with 8-bit quantisation in the
loop, starting from the field's colour at each vertex seen head on
(workers/stages/field_colours.py: the SDF field's or the opacity grid's):
- `vertex` (BakedSDF): per-vertex diffuse + spherical Gaussians (pipeline/appearance_fitting.py),
  stored per vertex or, with `appearance.parameterisation=hash_grid`, predicted at each vertex
  by a hash grid (pipeline/vertex_hash_grid.py) and exported per vertex all the same;
- `triplane` (BOG): triplanes + a low-resolution voxel grid of features decoded to diffuse +
  spherical Gaussians (pipeline/volume_textures.py, pipeline/texture_fitting.py), the vertex
  colours splatted into the voxel grid to start.
Writes:
  appearance/codes.npz     vertex: uint8 diffuse [V, 3], mean [V, 3, 3], colour [V, 3, 3],
                           sharpness [V, 3], clear [3]; bool near [F]
  appearance/textures.npz  triplane: uint8 planes [3, P, P, 24], voxels [V, V, V, 24], clear [3]
  appearance/params.npz    the fitted logits (float32), for the unquantised evaluation row
  appearance/hash_grid.npz vertex with appearance.parameterisation=hash_grid: the trained
                           tables and decoder (pipeline/vertex_hash_grid.py), in the
                           checkpoint format (pipeline/checkpoints.py)
  appearance/fit.json      the model and the loss / PSNR history
  appearance/cameras.json  the training cameras (normalised scene coordinates, by photo name):
                           the viewer's "jump to a training camera" list
The fit is data-parallel over every device the stage's task holds (pipeline/pixel_sharding.py).
Figures: model, vertices, faces, near_share and parameterisation (vertex), texels (triplane),
pixels, devices, steps, train_psnr, pixels_per_s, fit_s.
"""

from __future__ import annotations

import tempfile
from pathlib import Path

import jax
import numpy as np

from pipeline import texture_fitting, volume_textures
from pipeline.appearance_fitting import (
    FitProgress,
    concatenate,
    fit_appearance,
    init_params,
    to_uint8,
    view_pixels,
)
from pipeline.checkpoints import to_bytes
from pipeline.config import ReconstructionConfig
from pipeline.data_parallel import data_mesh
from pipeline.spherical_gaussians import near_faces
from pipeline.vertex_hash_grid import fit_hash_grid
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh
from workers.rasterisation import rasterise_on_ray, whole_raster
from workers.stage_manifest import job_key
from workers.stages.base import SUBTASKS
from workers.stages.field import load_job_dataset
from workers.stages.field_colours import load_field_colours

FOLDER = "appearance"
RASTER_SHARE = 0.1  # of the stage's progress bar


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    vertices, faces = get_mesh(store, job_id, "simplify")
    colours = load_field_colours(store, job_id, config)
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
    background = store.get_json(job_key(job_id, "field/field.json"))["background"]
    missed = pixels.rgb[~pixels.hit]
    if background is not None:
        clear = np.asarray(background, np.float32)
    else:
        clear = missed.mean(axis=0) if len(missed) else np.full(3, 0.5, np.float32)
    diffuse = colours.head_on(vertices, faces)
    settings = config.appearance
    model = config.appearance_model()
    # Data-parallel over every device the task was given (its GPUs; one CPU device).
    device_mesh = data_mesh(jax.local_devices())

    def report(p: FitProgress) -> None:
        fraction = RASTER_SHARE + (1 - RASTER_SHARE) * p.step / p.steps
        progress(fraction, f"step {p.step}/{p.steps}  psnr {p.psnr:.1f} dB ({model})")

    if model == "triplane":
        initial = volume_textures.init_params(
            settings.triplane_resolution,
            settings.voxel_resolution,
            vertices,
            diffuse,
            clear,
            config.seed,
        )
        result = texture_fitting.fit_textures(
            pixels, vertices, initial, settings, seed=config.seed, progress=report, mesh=device_mesh
        )
        textures = texture_fitting.to_uint8(result.params)
        store.put_arrays(job_key(job_id, f"{FOLDER}/textures.npz"), **textures)
        figures = {"texels": int(textures["planes"][..., 0].size + textures["voxels"][..., 0].size)}
    else:
        if settings.parameterisation == "hash_grid":
            result, grid = fit_hash_grid(
                pixels, vertices, diffuse, clear, settings, seed=config.seed, progress=report,
                mesh=device_mesh,
            )  # fmt: skip
            grid_bytes = to_bytes(grid, settings.steps)  # as field/params.npz: from_bytes reads it
            store.put_bytes(job_key(job_id, f"{FOLDER}/hash_grid.npz"), grid_bytes)
        else:
            initial = init_params(len(vertices), diffuse, clear, config.seed)
            result = fit_appearance(
                pixels, initial, settings, seed=config.seed, progress=report, mesh=device_mesh
            )
        codes = to_uint8(result.params)
        store.put_arrays(job_key(job_id, f"{FOLDER}/codes.npz"), near=near, **codes)
        figures = {
            "near_share": float(near.mean()) if len(near) else 0.0,
            "parameterisation": settings.parameterisation,
        }
    store.put_arrays(job_key(job_id, f"{FOLDER}/params.npz"), **result.params)
    history = [vars(h) for h in result.history]
    store.put_json(job_key(job_id, f"{FOLDER}/fit.json"), {"model": model, "history": history})
    names = [dataset.names[i] for i in dataset.train]
    store.put_json(
        job_key(job_id, f"{FOLDER}/cameras.json"),
        {"cameras": [c.to_dict(n) for c, n in zip(cameras, names, strict=True)]},
    )
    last = result.history[-1]
    return {
        "model": model,
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        **figures,
        "pixels": int(len(pixels)),
        "devices": device_mesh.devices.size,
        "steps": settings.steps,
        "train_psnr": round(last.psnr, 2),
        "pixels_per_s": round(last.pixels_per_s),
        "fit_s": round(result.seconds, 2),
        SUBTASKS: rasterising.subtasks(),
        "note": f"{model} appearance, {settings.steps} steps, train PSNR {last.psnr:.1f} dB",
    }


def fitted_model(store: ArtifactStore, job_id: str) -> str:
    """The appearance model the job's appearance stage fitted (`vertex` or `triplane`)."""
    return store.get_json(job_key(job_id, f"{FOLDER}/fit.json")).get("model", "vertex")

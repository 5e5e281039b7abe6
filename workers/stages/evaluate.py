"""The evaluate stage: held-out views scored at each real-time concession (BOG Table 9).

Rows, each PSNR / SSIM / LPIPS (AlexNet) averaged over the held-out photos:
  field              the field's own volume renders (the field stage's `field/heldout/`)
  mesh_field_colour  the simplified mesh, coloured by the field at each pixel's surface point
                     and view direction (the mesh with the field's offline appearance)
  mesh_realtime      the mesh with the fitted real-time appearance (per-vertex SGs or BOG's
                     volume textures), before 8-bit rounding
  mesh_8bit          the exported file read back (pipeline/gltf_export.decode_glb) and drawn
                     by the reference renderer (pipeline/reference_renderer.py)
Writes report/metrics.json (the table, sizes, per-view scores) and evaluate/<view>.png (the
8-bit renders). Figures: each row's PSNR, the quantisation cost (dB), file and GPU bytes.
"""

from __future__ import annotations

import io
import tempfile
from collections.abc import Callable
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from pipeline.appearance_fitting import codes as params_codes
from pipeline.config import ReconstructionConfig
from pipeline.gltf_export import decode_glb
from pipeline.image_metrics import psnr, ssim
from pipeline.lpips import lpips
from pipeline.rasteriser import interpolate, rasterise
from pipeline.raycast import RayCaster
from pipeline.rays import camera_rays
from pipeline.reference_renderer import shade_codes, shade_raster, shade_texels
from pipeline.spherical_gaussians import KEYS
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key
from workers.stages.appearance import fitted_model
from workers.stages.export import load_asset
from workers.stages.field import flat_stem, load_job_dataset, png_bytes
from workers.stages.field_colours import load_field_colours

FOLDER = "evaluate"
ROWS = ("field", "mesh_field_colour", "mesh_realtime", "mesh_8bit")


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    with tempfile.TemporaryDirectory(prefix="kiln-evaluate-") as tmp:
        dataset, _ = load_job_dataset(store, job_id, config, Path(tmp))
    if len(dataset.test) == 0:
        store.put_json(job_key(job_id, "report/metrics.json"), {"heldout_views": 0})
        return {"heldout_views": 0, "note": "no held-out views (data.holdout_every = 0)"}
    colours = load_field_colours(store, job_id, config)
    asset = load_asset(store, job_id)
    exported = decode_glb(store.get_bytes(job_key(job_id, "export/scene.glb")))
    realtime = _unquantised_renderer(store, job_id, asset)
    caster = RayCaster(asset.vertices, asset.faces.astype(np.int32))
    exported_caster = RayCaster(exported.vertices, exported.faces.astype(np.int32))
    clear = asset.clear.astype(np.float32) / 255.0

    scores: dict[str, list[dict]] = {row: [] for row in ROWS}
    for done, index in enumerate(dataset.test, start=1):
        camera, photo, name = dataset.cameras[index], dataset.images[index], dataset.names[index]
        raster = rasterise(caster, camera)
        renders = {
            "field": _stored_render(store, job_id, name),
            "mesh_field_colour": _field_coloured(colours, asset, raster, camera, clear),
            "mesh_realtime": realtime(raster, camera),
            "mesh_8bit": shade_raster(exported, rasterise(exported_caster, camera), camera),
        }
        store.put_bytes(
            job_key(job_id, f"{FOLDER}/{flat_stem(name)}.png"), png_bytes(renders["mesh_8bit"])
        )
        for row, image in renders.items():
            scores[row].append(_score(image, photo) | {"view": name})
        progress(done / len(dataset.test), f"held-out view {done}/{len(dataset.test)}")

    table = {row: _mean(values) for row, values in scores.items()}
    glb = store.get_bytes(job_key(job_id, "export/scene.glb"))
    packed = store.get_bytes(job_key(job_id, "export/scene.glb.gz"))
    metrics = {
        "heldout_views": len(dataset.test),
        "table": table,
        "per_view": scores,
        "bytes": {"glb": len(glb), "glb_gz": len(packed)},
    }
    store.put_json(job_key(job_id, "report/metrics.json"), metrics)
    cost = table["mesh_realtime"]["psnr"] - table["mesh_8bit"]["psnr"]
    return {
        "heldout_views": len(dataset.test),
        **{f"{row}_psnr": round(table[row]["psnr"], 2) for row in ROWS},
        "mesh_8bit_ssim": round(table["mesh_8bit"]["ssim"], 4),
        "mesh_8bit_lpips": round(table["mesh_8bit"]["lpips"], 4),
        "quantisation_cost_db": round(cost, 3),
        "note": (
            f"PSNR field {table['field']['psnr']:.2f} -> mesh {table['mesh_8bit']['psnr']:.2f} dB"
        ),
    }


def _unquantised_renderer(store: ArtifactStore, job_id: str, asset) -> Callable:
    """`render(raster, camera)` of the fitted appearance before 8-bit rounding: the logits of
    `appearance/params.npz` through their sigmoid, per-vertex codes or volume textures."""
    stored = store.get_arrays(job_key(job_id, "appearance/params.npz"))
    clear = np.asarray(jax.nn.sigmoid(stored["clear"]))
    if fitted_model(store, job_id) == "triplane":

        def textured(raster, camera):
            return shade_texels(
                stored["planes"],
                stored["voxels"],
                jax.nn.sigmoid,
                asset.vertices,
                asset.faces,
                clear,
                raster,
                camera,
            )

        return textured
    fitted = {key: jnp.asarray(stored[key]) for key in KEYS}
    codes = {k: np.asarray(v) for k, v in params_codes(fitted, quantised=False).items()}

    def per_vertex(raster, camera):
        return shade_codes(codes, asset.faces, asset.near, clear, raster, camera)

    return per_vertex


def _stored_render(store: ArtifactStore, job_id: str, name: str) -> np.ndarray:
    data = store.get_bytes(job_key(job_id, f"field/heldout/{flat_stem(name)}.png"))
    with Image.open(io.BytesIO(data)) as image:
        return np.asarray(image.convert("RGB"), np.float32) / 255.0


def _field_coloured(colours, asset, raster, camera, clear) -> np.ndarray:
    """The mesh drawn with the field's colour at each pixel's surface point."""
    _, dirs = camera_rays(camera)
    points = interpolate(raster, asset.faces.astype(np.int64), asset.vertices)
    covered = raster.covered.ravel()
    image = np.broadcast_to(np.asarray(clear, np.float32), (covered.size, 3)).copy()
    if covered.any():
        image[covered] = colours.surface(
            points.reshape(-1, 3)[covered], dirs.reshape(-1, 3)[covered]
        )
    return image.reshape(camera.height, camera.width, 3)


def _score(image: np.ndarray, photo: np.ndarray) -> dict:
    image = np.clip(image, 0.0, 1.0)
    return {"psnr": psnr(image, photo), "ssim": ssim(image, photo), "lpips": lpips(image, photo)}


def _mean(values: list[dict]) -> dict:
    return {key: float(np.mean([v[key] for v in values])) for key in ("psnr", "ssim", "lpips")}

"""The export stage: `simplify/` + `appearance/` -> `export/scene.glb`, `scene.glb.gz` and
`viewer/index.html`.

The mesh as the viewer draws it and its 8-bit appearance, encoded as glTF 2.0
(pipeline/gltf_export.py): per-vertex spherical Gaussians (a 3-lobe and a 1-lobe primitive) or
BOG's triplane + voxel textures (one primitive, nine PNG textures), with the decodings and the
scene's bounds and transform in `extras`. Coordinates are the scene's normalised ones (the cameras'
too); `extras.scene_transform` maps them back to the photos' world frame, and
`extras.cameras` lists the training cameras for the viewer. The viewer bundle
(pipeline/viewer_bundle.py, one self-contained HTML file) goes beside the scene, so a link to
`export/viewer/index.html` opens it from object storage or through the API's `/viewer/{job}`.
Figures: glb_bytes, gz_bytes, gpu_bytes (buffers and textures as uploaded), vertices, faces,
cameras.
"""

from __future__ import annotations

import numpy as np

from pipeline.baked_asset import BakedAsset
from pipeline.config import ReconstructionConfig
from pipeline.gltf_export import encode_glb, gzip_bytes
from pipeline.spherical_gaussians import KEYS
from pipeline.textured_asset import TexturedAsset
from pipeline.viewer_bundle import viewer_html
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh
from workers.stage_manifest import job_key
from workers.stages.appearance import fitted_model

FOLDER = "export"
VIEWER = "viewer/index.html"


def load_asset(store: ArtifactStore, job_id: str) -> BakedAsset | TexturedAsset:
    """The job's asset from `simplify/` and `appearance/` (before encoding): per-vertex codes
    or volume textures, whichever model the appearance stage fitted."""
    vertices, faces = get_mesh(store, job_id, "simplify")
    transform = store.get_json(job_key(job_id, "field/field.json"))["transform"]
    extras = {"scene_transform": transform, "coordinates": "normalised scene"}
    cameras_key = job_key(job_id, "appearance/cameras.json")
    if store.exists(cameras_key):  # jobs whose appearance stage ran before cameras were kept
        extras["cameras"] = store.get_json(cameras_key)["cameras"]
    vertices, faces = vertices.astype(np.float32), faces.astype(np.uint32)
    if fitted_model(store, job_id) == "triplane":
        data = store.get_arrays(job_key(job_id, "appearance/textures.npz"))
        return TexturedAsset(
            vertices, faces, data["planes"], data["voxels"], data["clear"], extras=extras
        )
    data = store.get_arrays(job_key(job_id, "appearance/codes.npz"))
    codes = {key: data[key] for key in KEYS}
    return BakedAsset(
        vertices, faces, data["near"].astype(bool), codes, data["clear"], extras=extras
    )


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    progress(0.0, "encoding glTF")
    asset = load_asset(store, job_id)
    glb = encode_glb(asset)
    packed = gzip_bytes(glb)
    store.put_bytes(job_key(job_id, f"{FOLDER}/scene.glb"), glb)
    store.put_bytes(job_key(job_id, f"{FOLDER}/scene.glb.gz"), packed)
    store.put_bytes(job_key(job_id, f"{FOLDER}/{VIEWER}"), viewer_html().encode("utf-8"))
    progress(1.0, f"scene.glb.gz {len(packed) / 1e6:.1f} MB")
    return {
        "vertices": int(len(asset.vertices)),
        "faces": int(len(asset.faces)),
        "glb_bytes": len(glb),
        "gz_bytes": len(packed),
        "gpu_bytes": gpu_bytes(asset, glb),
        "cameras": len(asset.extras.get("cameras", [])),
        "note": f"scene.glb {len(glb) / 1e6:.1f} MB, gzipped {len(packed) / 1e6:.1f} MB",
    }


def gpu_bytes(asset: BakedAsset | TexturedAsset, glb: bytes) -> int:
    """What the viewer uploads: per-vertex codes are all in the GLB's binary chunk; textured
    assets upload positions (12 bytes a vertex), COLOR_0 (4), indices (12 a face) and the
    decoded RGBA8 textures, not the PNGs the chunk holds."""
    if isinstance(asset, TexturedAsset):
        buffers = 16 * len(asset.vertices) + 12 * len(asset.faces)
        return int(buffers + asset.planes.nbytes + asset.voxels.nbytes)
    json_length = int.from_bytes(glb[12:16], "little")
    return int.from_bytes(glb[20 + json_length : 24 + json_length], "little")

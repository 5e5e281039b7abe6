"""The export stage: `simplify/` + `appearance/` -> `export/scene.glb`, `scene.glb.gz` and
`viewer/index.html`.

The mesh as the viewer draws it and its 8-bit per-vertex spherical Gaussians, encoded as glTF
2.0 (pipeline/gltf_export.py: a 3-lobe and a 1-lobe primitive, the decodings and the scene's
bounds and transform in `extras`). Coordinates are the scene's normalised ones (the cameras'
too); `extras.scene_transform` maps them back to the photos' world frame, and
`extras.cameras` lists the training cameras for the viewer. The viewer bundle
(pipeline/viewer_bundle.py, one self-contained HTML file) goes beside the scene, so a link to
`export/viewer/index.html` opens it from object storage or through the API's `/viewer/{job}`.
Figures: glb_bytes, gz_bytes, gpu_bytes (vertex and index buffers as uploaded), vertices,
faces, primitives.
"""

from __future__ import annotations

import numpy as np

from pipeline.baked_asset import BakedAsset
from pipeline.config import ReconstructionConfig
from pipeline.gltf_export import encode_glb, gzip_bytes
from pipeline.spherical_gaussians import KEYS
from pipeline.viewer_bundle import viewer_html
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh
from workers.stage_manifest import job_key

FOLDER = "export"
VIEWER = "viewer/index.html"


def load_asset(store: ArtifactStore, job_id: str) -> BakedAsset:
    """The job's baked asset from `simplify/` and `appearance/` (before encoding)."""
    vertices, faces = get_mesh(store, job_id, "simplify")
    data = store.get_arrays(job_key(job_id, "appearance/codes.npz"))
    codes = {key: data[key] for key in KEYS}
    near, clear = data["near"], data["clear"]
    transform = store.get_json(job_key(job_id, "field/field.json"))["transform"]
    extras = {"scene_transform": transform, "coordinates": "normalised scene"}
    cameras_key = job_key(job_id, "appearance/cameras.json")
    if store.exists(cameras_key):  # jobs whose appearance stage ran before cameras were kept
        extras["cameras"] = store.get_json(cameras_key)["cameras"]
    return BakedAsset(
        vertices.astype(np.float32),
        faces.astype(np.uint32),
        near.astype(bool),
        codes,
        clear,
        extras=extras,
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
        "gpu_bytes": _binary_chunk_bytes(glb),
        "cameras": len(asset.extras.get("cameras", [])),
        "note": f"scene.glb {len(glb) / 1e6:.1f} MB, gzipped {len(packed) / 1e6:.1f} MB",
    }


def _binary_chunk_bytes(glb: bytes) -> int:
    """The GLB's binary chunk: every buffer the viewer uploads to the GPU."""
    json_length = int.from_bytes(glb[12:16], "little")
    return int.from_bytes(glb[20 + json_length : 24 + json_length], "little")

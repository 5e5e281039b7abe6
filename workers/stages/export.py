"""The export stage: `simplify/` + `appearance/` -> `export/scene.glb` and `scene.glb.gz`.

The mesh as the viewer draws it and its 8-bit per-vertex spherical Gaussians, encoded as glTF
2.0 (pipeline/gltf_export.py: a 3-lobe and a 1-lobe primitive, the decodings and the scene's
bounds and transform in `extras`). Coordinates are the scene's normalised ones (the cameras'
too); `extras.kiln.scene_transform` maps them back to the photos' world frame.
Figures: glb_bytes, gz_bytes, gpu_bytes (vertex and index buffers as uploaded), vertices,
faces, primitives.
"""

from __future__ import annotations

import numpy as np

from pipeline.baked_asset import BakedAsset
from pipeline.config import ReconstructionConfig
from pipeline.gltf_export import encode_glb, gzip_bytes
from pipeline.spherical_gaussians import KEYS
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh
from workers.stage_manifest import job_key

FOLDER = "export"


def load_asset(store: ArtifactStore, job_id: str) -> BakedAsset:
    """The job's baked asset from `simplify/` and `appearance/` (before encoding)."""
    vertices, faces = get_mesh(store, job_id, "simplify")
    data = store.get_arrays(job_key(job_id, "appearance/codes.npz"))
    codes = {key: data[key] for key in KEYS}
    near, clear = data["near"], data["clear"]
    transform = store.get_json(job_key(job_id, "field/field.json"))["transform"]
    return BakedAsset(
        vertices.astype(np.float32),
        faces.astype(np.uint32),
        near.astype(bool),
        codes,
        clear,
        extras={"scene_transform": transform, "coordinates": "normalised scene"},
    )


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    progress(0.0, "encoding glTF")
    asset = load_asset(store, job_id)
    glb = encode_glb(asset)
    packed = gzip_bytes(glb)
    store.put_bytes(job_key(job_id, f"{FOLDER}/scene.glb"), glb)
    store.put_bytes(job_key(job_id, f"{FOLDER}/scene.glb.gz"), packed)
    progress(1.0, f"scene.glb.gz {len(packed) / 1e6:.1f} MB")
    return {
        "vertices": int(len(asset.vertices)),
        "faces": int(len(asset.faces)),
        "glb_bytes": len(glb),
        "gz_bytes": len(packed),
        "gpu_bytes": _binary_chunk_bytes(glb),
        "note": f"scene.glb {len(glb) / 1e6:.1f} MB, gzipped {len(packed) / 1e6:.1f} MB",
    }


def _binary_chunk_bytes(glb: bytes) -> int:
    """The GLB's binary chunk: every buffer the viewer uploads to the GPU."""
    json_length = int.from_bytes(glb[12:16], "little")
    return int.from_bytes(glb[20 + json_length : 24 + json_length], "little")

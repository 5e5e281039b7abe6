"""A job's meshes in the artifact store: `<folder>/mesh.npz` (what the next stage reads:
vertices [n, 3] float32 in normalised scene coordinates, faces [m, 3] int32) beside
`<folder>/mesh.ply` (the same, binary PLY, for MeshLab or Blender)."""

from __future__ import annotations

import numpy as np
import trimesh

from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key


def put_mesh(
    store: ArtifactStore, job_id: str, folder: str, vertices: np.ndarray, faces: np.ndarray
) -> trimesh.Trimesh:
    """Write both files; returns the mesh (unprocessed) for figures such as watertightness."""
    vertices, faces = vertices.astype(np.float32), faces.astype(np.int32)
    store.put_arrays(job_key(job_id, f"{folder}/mesh.npz"), vertices=vertices, faces=faces)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    store.put_bytes(job_key(job_id, f"{folder}/mesh.ply"), mesh.export(file_type="ply"))
    return mesh


def get_mesh(store: ArtifactStore, job_id: str, folder: str) -> tuple[np.ndarray, np.ndarray]:
    """(vertices, faces) of `<folder>/mesh.npz`."""
    arrays = store.get_arrays(job_key(job_id, f"{folder}/mesh.npz"))
    return arrays["vertices"], arrays["faces"]

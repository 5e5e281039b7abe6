"""The simplify stage: `mesh/` -> `simplify/`, the mesh as the viewer will draw it.

In order: quadric decimation to `simplify.target_faces` or `simplify.ratio` (if asked; sharded
over chunks on Ray for large meshes, workers/sharded_simplification.py), camera culling (if
asked: rasterise every training view on Ray, keep the faces some pixel sees plus
`simplify.cull_rings` one-rings, pipeline/camera_culling.py), then vertex-cache and
vertex-fetch ordering (pipeline/vertex_cache.py). Writes:
  simplify/mesh.npz   vertices [n, 3] float32 (normalised scene coordinates), faces [m, 3] int32
  simplify/mesh.ply   the same, binary PLY
Figures: vertices and faces in and out of each step, ACMR at FIFO 16 and 32 before and after
ordering, buffer bytes (float32 positions + uint32 indices), seconds per step.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.camera_culling import cull, dilate, seen_mask
from pipeline.config import ReconstructionConfig
from pipeline.errors import InputError
from pipeline.quadric_simplification import target_face_count
from pipeline.vertex_cache import acmr, optimise_order
from workers.artifact_store import ArtifactStore
from workers.mesh_artifacts import get_mesh, put_mesh
from workers.rasterisation import rasterise_on_ray
from workers.sharded_simplification import simplify_on_ray
from workers.stages.base import SUBTASKS
from workers.stages.field import load_job_dataset

FOLDER = "simplify"


def run(store: ArtifactStore, job_id: str, config: ReconstructionConfig, progress) -> dict:
    settings = config.simplify
    vertices, faces = get_mesh(store, job_id, "mesh")
    if len(faces) == 0:
        raise InputError(
            "the baked mesh is empty: the field found no surface where the cameras look; "
            "check that the photos overlap, or train the field longer (field.steps)"
        )
    figures: dict = {"vertices_in": int(len(vertices)), "faces_in": int(len(faces))}
    tasks = []

    target = target_face_count(len(faces), settings.target_faces, settings.ratio)
    if target < len(faces):
        progress(0.0, f"decimating {len(faces):,} faces to {target:,}")
        start = time.perf_counter()
        mesh, decimation = simplify_on_ray(vertices, faces, target, settings.chunk_faces)
        vertices, faces = mesh.vertices, mesh.faces
        tasks.append(decimation)
        figures |= {"faces_decimated": int(len(faces)), "decimate_s": _since(start)}

    if settings.cull:
        progress(0.4, "culling: rasterising the training views")
        start = time.perf_counter()
        with tempfile.TemporaryDirectory(prefix="kiln-simplify-") as tmp:
            dataset, _ = load_job_dataset(store, job_id, config, Path(tmp))
        cameras = [dataset.cameras[i] for i in dataset.train]
        seen_ids, rasterising = rasterise_on_ray(vertices, faces, cameras)
        keep = dilate(faces, seen_mask(len(faces), seen_ids), settings.cull_rings)
        before = len(faces)
        vertices, faces, _ = cull(vertices, faces, keep)
        tasks.append(rasterising)
        figures |= {
            "faces_culled": int(before - len(faces)),
            "culled_share": float(1.0 - len(faces) / before),
            "cull_s": _since(start),
        }

    progress(0.8, "ordering for the vertex cache")
    start = time.perf_counter()
    figures |= {"acmr_16_before": acmr(faces, 16), "acmr_32_before": acmr(faces, 32)}
    vertices, faces, _ = optimise_order(vertices, faces)
    figures |= {
        "acmr_16": acmr(faces, 16),
        "acmr_32": acmr(faces, 32),
        "reorder_s": _since(start),
        "vertices": int(len(vertices)),
        "faces": int(len(faces)),
        "bytes": int(vertices.astype(np.float32).nbytes + faces.astype(np.uint32).nbytes),
    }
    put_mesh(store, job_id, FOLDER, vertices, faces)
    progress(1.0, f"{len(faces):,} faces, ACMR {figures['acmr_32']:.2f} (FIFO 32)")
    if tasks:
        figures[SUBTASKS] = tasks[0].subtasks(*tasks[1:])
    figures["note"] = (
        f"{figures['faces_in']:,} -> {len(faces):,} faces, "
        f"ACMR {figures['acmr_32_before']:.2f} -> {figures['acmr_32']:.2f}"
    )
    return figures


def _since(start: float) -> float:
    return round(time.perf_counter() - start, 3)

"""Camera culling (BOG, "Simplification and culling"): drop the faces no training camera sees.

Terms: `seen` is a [F] bool mask of the faces that cover at least one pixel centre of at least
one training view (from the rasteriser's face ids, pipeline/rasteriser.py). A face seen by no
pixel centre can still cover a sliver of a pixel at a silhouette, or be seen from a held-out
view between two training views; `dilate` grows the kept set by whole one-rings (faces that
share a vertex with a kept face), `rings` times, so silhouettes keep no holes.

Culling comes after simplification, as BOG insists: simplifiers are not robust to the many
small holes culling makes.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np


def seen_mask(face_count: int, seen_ids: Iterable[np.ndarray]) -> np.ndarray:
    """[face_count] bool: the union of every view's seen face ids."""
    seen = np.zeros(face_count, bool)
    for ids in seen_ids:
        seen[ids] = True
    return seen


def dilate(faces: np.ndarray, keep: np.ndarray, rings: int) -> np.ndarray:
    """`keep` [F] bool grown `rings` times by the faces sharing a vertex with a kept face."""
    keep = keep.copy()
    vertex_count = int(faces.max()) + 1 if len(faces) else 0
    for _ in range(rings):
        touched = np.zeros(vertex_count, bool)
        touched[faces[keep].ravel()] = True
        grown = keep | touched[faces].any(axis=1)
        if np.array_equal(grown, keep):
            break
        keep = grown
    return keep


def cull(
    vertices: np.ndarray, faces: np.ndarray, keep: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The mesh of the kept faces, with unused vertices dropped: (vertices, faces, kept vertex
    ids [V'] into the input, for carrying per-vertex attributes along)."""
    kept_faces = faces[keep]
    used, local = np.unique(kept_faces, return_inverse=True)
    return vertices[used], local.reshape(-1, 3).astype(np.int32), used

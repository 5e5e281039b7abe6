"""Quadric edge-collapse simplification (Garland and Heckbert 1997), whole or in spatial chunks.

Terms: a mesh is `vertices` [V, 3] float32 and `faces` [F, 3] int32. `target_faces` is the face
count asked for; the simplifier stops at or just below it (or earlier, when no edge is cheap
enough to collapse at its aggressiveness `agg`).

One call of `fast-simplification` (Fast-Quadric-Mesh-Simplification) runs on one core and
holds the whole mesh. A mesh too large for one call is cut into `k` spatial chunks
(`split_chunks`: recursive quantile cuts across the longest axis, so chunks hold about equal
face counts). Each chunk is simplified on its own with its open border held fixed
(`preserve_border`: no edge touching a border vertex collapses), so the vertices on a seam
between chunks come out of both chunks unmoved, bit for bit. `merge_chunks` welds them by
position: the result has no cracks, and is watertight where the input was. The price is a band
of unsimplified triangles along the seams; chunks are few (one or two per worker), so the band
is thin. Borders of the input mesh itself are held too, which the whole-mesh call does not do.
"""

from __future__ import annotations

from dataclasses import dataclass

import fast_simplification
import numpy as np

AGGRESSIVENESS = 7.0  # fast-simplification's default: the quality/speed trade-off it documents


@dataclass(frozen=True)
class SimplifiedMesh:
    vertices: np.ndarray  # [V', 3] float32
    faces: np.ndarray  # [F', 3] int32


def simplify(
    vertices: np.ndarray,
    faces: np.ndarray,
    target_faces: int,
    *,
    preserve_border: bool = False,
    agg: float = AGGRESSIVENESS,
) -> SimplifiedMesh:
    """The mesh decimated to about `target_faces` faces, in one call."""
    _check_mesh(vertices, faces)
    if target_faces >= len(faces):
        return SimplifiedMesh(np.asarray(vertices, np.float32), np.asarray(faces, np.int32))
    points, triangles = fast_simplification.simplify(
        np.asarray(vertices, np.float64),
        np.ascontiguousarray(faces, dtype=np.int32),
        target_count=max(int(target_faces), 1),
        agg=agg,
        preserve_border=preserve_border,
    )
    return SimplifiedMesh(points.astype(np.float32), triangles.astype(np.int32))


def target_face_count(faces: int, target_faces: int | None, ratio: float | None) -> int:
    """The face count to reach: `target_faces` if given, else `ratio` of `faces`."""
    if target_faces is not None:
        return min(int(target_faces), faces)
    if ratio is None:
        return faces
    return max(1, round(faces * ratio))


def split_chunks(vertices: np.ndarray, faces: np.ndarray, chunks: int) -> np.ndarray:
    """[F] int32 chunk label of each face, in 0 .. chunks - 1: spatially coherent chunks of
    about equal size. Recursive quantile cuts across the longest axis split the vertices; a
    face goes with its first vertex (a third of the memory traffic of centroids, as coherent)."""
    _check_mesh(vertices, faces)
    if chunks < 1:
        raise ValueError(f"chunks must be >= 1, got {chunks}")
    labels = np.zeros(len(vertices), np.int32)
    _cut(np.asarray(vertices, np.float32), np.arange(len(vertices)), 0, chunks, labels)
    return labels[faces[:, 0]]


def _cut(positions: np.ndarray, ids: np.ndarray, first: int, count: int, labels) -> None:
    """Give the points `ids` the labels first .. first + count - 1, cutting each set across
    its longest axis at the share of points its labels take. The cut is placed at the
    quantile of an even subsample (at most `_CUT_SAMPLE` points): shares are right to a
    fraction of a percent at a small part of the cost of an exact partition."""
    if count == 1:
        labels[ids] = first
        return
    sample = positions[ids[:: max(1, len(ids) // _CUT_SAMPLE)]]
    axis = int(np.argmax(sample.max(axis=0) - sample.min(axis=0)))
    left = count // 2
    cut = np.quantile(sample[:, axis], left / count)
    below = positions[ids, axis] < cut
    _cut(positions, ids[below], first, left, labels)
    _cut(positions, ids[~below], first + left, count - left, labels)


_CUT_SAMPLE = 100_000


def chunk_mesh(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, chunk: int):
    """The faces labelled `chunk` as a mesh of their own: (vertices, faces) re-indexed, the
    vertices in their original order."""
    own = faces[labels == chunk]
    used = np.zeros(len(vertices), bool)
    used[own] = True
    local = np.cumsum(used, dtype=np.int64) - 1  # old index -> new, where used
    return vertices[used], local[own].astype(np.int32)


def simplify_chunk(
    vertices: np.ndarray,
    faces: np.ndarray,
    labels: np.ndarray,
    chunk: int,
    ratio: float,
    agg: float = AGGRESSIVENESS,
) -> SimplifiedMesh:
    """Chunk `chunk` decimated to `ratio` of its faces, its border (the seams) held fixed."""
    points, own = chunk_mesh(vertices, faces, labels, chunk)
    return simplify(points, own, max(1, round(len(own) * ratio)), preserve_border=True, agg=agg)


def merge_chunks(parts: list[SimplifiedMesh]) -> SimplifiedMesh:
    """One mesh from simplified chunks, their border vertices welded by exact position (seams
    were held fixed, so both sides carry the same float32 coordinates). Only border vertices
    are welded: coincident vertices inside a chunk (marching cubes makes a few where the
    surface passes through a grid point) stay as they were."""
    parts = [p for p in parts if len(p.faces)]
    if not parts:
        return SimplifiedMesh(np.zeros((0, 3), np.float32), np.zeros((0, 3), np.int32))
    offsets = np.cumsum([0] + [len(p.vertices) for p in parts[:-1]])
    points = np.concatenate([p.vertices for p in parts]).astype(np.float32)
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offsets, strict=True)])
    border = np.concatenate([border_vertices(p.faces, len(p.vertices)) for p in parts])
    target = np.arange(len(points))
    ids = np.flatnonzero(border)
    keys = np.ascontiguousarray(points[ids]).view(np.dtype((np.void, 12))).ravel()
    _, first, inverse = np.unique(keys, return_index=True, return_inverse=True)
    target[ids] = ids[first][inverse.ravel()]  # each border vertex -> its first twin
    kept = np.flatnonzero(target == np.arange(len(points)))
    rank = np.full(len(points), -1, np.int64)
    rank[kept] = np.arange(len(kept))
    return SimplifiedMesh(points[kept], rank[target][faces].astype(np.int32))


def border_vertices(faces: np.ndarray, count: int) -> np.ndarray:
    """[count] bool: vertices on an edge that only one face uses."""
    edges = np.sort(faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1).astype(np.int64)
    codes, uses = np.unique(edges[:, 0] * count + edges[:, 1], return_counts=True)
    once = codes[uses == 1]
    mask = np.zeros(count, bool)
    mask[once // count] = True
    mask[once % count] = True
    return mask


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> None:
    if np.ndim(vertices) != 2 or np.shape(vertices)[1] != 3:
        raise ValueError(f"vertices must be [V, 3], got {np.shape(vertices)}")
    if np.ndim(faces) != 2 or np.shape(faces)[1] != 3:
        raise ValueError(f"faces must be [F, 3], got {np.shape(faces)}")
    if len(faces) == 0:
        raise ValueError("the mesh has no faces")

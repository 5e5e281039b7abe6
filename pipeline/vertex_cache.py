"""Vertex-cache and vertex-fetch ordering of a triangle mesh, and its average cache miss ratio.

BakedSDF orders its baked mesh for the GPU: triangles in an order that reuses the post-transform
vertex cache (meshoptimizer's meshopt_optimizeVertexCache, a Forsyth-style greedy with tuned
scores), then vertices renumbered in first-use order (meshopt_optimizeVertexFetchRemap), so the
vertex buffer is read front to back. It reports the result as ACMR at FIFO 16 and FIFO 32, as
Sander et al. do.

Terms:
- `vertices` [V, 3]: positions (any dtype; returned as given). `faces` [F, 3] int: vertex
  indices, one row per triangle, F >= 1.
- `remap` [V] int64: old vertex index -> new vertex index, a permutation of range(V); carry a
  per-vertex attribute along with `new_attr = np.empty_like(attr); new_attr[remap] = attr`.
  Vertices that no face uses keep their relative order after all used ones (meshopt would
  drop them; keeping them makes `remap` a permutation).
- Winding: meshopt only reorders triangles, copying each one's corners (a, b, c) as they are,
  so every triangle keeps its corner order and hence its orientation.
- ACMR (average cache miss ratio): vertex-shader invocations (cache misses) / F, for a FIFO
  cache of `cache_size` entries that starts empty. Indices are fed one at a time; a hit leaves
  the FIFO as it is, a miss pushes the vertex and drops the oldest entry when full. Best case
  about 0.5 on a large regular mesh, worst case 3.

Binding: `meshoptimizer==0.2.30a0` from PyPI, the Python package of the upstream repository
(zeux/meshoptimizer, library version 0.22). It is an sdist whose C++ compiles with the
machine's g++ in about 8 s, portable -O3 with no CPU-specific flags. `almeshopt` has a wheel,
but a third party's, and by its README built for AVX2 CPUs only. The package wraps the two
optimisers but not meshopt_analyzeVertexCache, which its compiled library exports; `acmr`
calls that symbol through ctypes on a handle of its own. With warp_size = 0 and
primgroup_size = 0 that function is exactly the FIFO above: a vertex is cached while fewer
than `cache_size` misses have followed its own (tests/pipeline/test_vertex_cache.py holds it
to a brute-force FIFO).
"""

from __future__ import annotations

import ctypes
import functools
import importlib.util
from collections.abc import Callable

import meshoptimizer
import numpy as np

_UNUSED = np.uint32(0xFFFFFFFF)  # what optimizeVertexFetchRemap writes for an unused vertex


class _VertexCacheStatistics(ctypes.Structure):
    """meshopt_VertexCacheStatistics (meshoptimizer.h, version 0.22)."""

    _fields_ = [
        ("vertices_transformed", ctypes.c_uint),
        ("warps_executed", ctypes.c_uint),
        ("acmr", ctypes.c_float),
        ("atvr", ctypes.c_float),
    ]


@functools.cache
def _analyze_vertex_cache() -> Callable[..., _VertexCacheStatistics]:
    """meshopt_analyzeVertexCache from the binding's compiled library, with its C signature."""
    spec = importlib.util.find_spec("meshoptimizer._meshoptimizer")
    if spec is None or spec.origin is None:
        raise ImportError("meshoptimizer's compiled library (_meshoptimizer) is missing")
    function = ctypes.CDLL(spec.origin).meshopt_analyzeVertexCache
    function.argtypes = [
        ctypes.c_void_p,  # indices (unsigned int*)
        ctypes.c_size_t,  # index_count
        ctypes.c_size_t,  # vertex_count
        ctypes.c_uint,  # cache_size
        ctypes.c_uint,  # warp_size
        ctypes.c_uint,  # primgroup_size
    ]
    function.restype = _VertexCacheStatistics
    return function


def _checked_indices(faces: np.ndarray, vertex_count: int | None) -> np.ndarray:
    """`faces` [F, 3] as a flat C-contiguous uint32 index buffer [3F]; ValueError if it is
    empty, not [F, 3] integers, or holds an index outside [0, vertex_count)."""
    faces = np.asarray(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape [F, 3], got {faces.shape}")
    if faces.shape[0] == 0:
        raise ValueError("faces is empty: need at least one triangle")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    low, high = int(faces.min()), int(faces.max())
    limit = int(_UNUSED) if vertex_count is None else vertex_count
    if low < 0 or high >= limit:
        raise ValueError(f"face indices must lie in [0, {limit}), got [{low}, {high}]")
    return np.ascontiguousarray(faces, dtype=np.uint32).reshape(-1)


def _checked_vertices(vertices: np.ndarray) -> np.ndarray:
    vertices = np.asarray(vertices)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must have shape [V, 3], got {vertices.shape}")
    if vertices.shape[0] == 0:
        raise ValueError("vertices is empty: need at least one vertex")
    return vertices


def _cache_order(indices: np.ndarray, vertex_count: int) -> np.ndarray:
    """meshopt_optimizeVertexCache: the triangles of `indices` [3F] uint32 reordered, [3F]."""
    ordered = np.empty_like(indices)
    meshoptimizer.optimize_vertex_cache(ordered, indices, len(indices), vertex_count)
    return ordered


def _first_use_remap(indices: np.ndarray, vertex_count: int) -> np.ndarray:
    """Old -> new vertex index [V] int64 in first-use order of `indices` [3F] uint32
    (meshopt_optimizeVertexFetchRemap), unused vertices numbered last in their own order."""
    remap = np.empty(vertex_count, np.uint32)
    used = meshoptimizer.optimize_vertex_fetch_remap(remap, indices, len(indices), vertex_count)
    unused = remap == _UNUSED
    remap = remap.astype(np.int64)
    remap[unused] = np.arange(used, vertex_count)
    return remap


def optimise_order(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reorder a mesh for the vertex cache, then its vertices to first-use order.

    vertices [V, 3], faces [F, 3] int into them. Returns (vertices [V, 3] in the input's
    dtype, faces [F, 3] int32, remap [V] int64) with new_vertices[remap] == vertices and
    new_faces the same oriented triangles as faces, renamed through remap and reordered.
    """
    vertices = _checked_vertices(vertices)
    vertex_count = vertices.shape[0]
    indices = _cache_order(_checked_indices(faces, vertex_count), vertex_count)
    remap = _first_use_remap(indices, vertex_count)
    new_vertices = np.empty_like(vertices)
    new_vertices[remap] = vertices
    new_faces = remap[indices].astype(np.int32).reshape(-1, 3)
    return new_vertices, new_faces, remap


def acmr(faces: np.ndarray, cache_size: int) -> float:
    """Average cache miss ratio of `faces` [F, 3] int, drawn in row order, through a FIFO
    post-transform cache of `cache_size` >= 3 entries: misses / F."""
    if cache_size < 3:
        raise ValueError(f"cache_size must be at least 3 (one triangle), got {cache_size}")
    indices = _checked_indices(faces, None)
    vertex_count = int(indices.max()) + 1
    stats = _analyze_vertex_cache()(
        indices.ctypes.data, len(indices), vertex_count, int(cache_size), 0, 0
    )
    return stats.vertices_transformed / (len(indices) // 3)

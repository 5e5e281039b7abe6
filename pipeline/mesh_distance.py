"""Surface distance between two triangle meshes: how far a simplified mesh strays from its input.

Terms: a mesh is `vertices` [V, 3] and `faces` [F, 3] (integer indices into `vertices`); a
triangle's corners are `a`, `b`, `c` [..., 3]. `points` [N, 3] are query points. A distance is
the unsigned Euclidean distance from a point to the closest point of a surface, in the mesh's
units; everything is computed in float64.

`point_to_mesh` is exact (up to rounding), not sampled. A face's spread is the largest distance
from its centroid to its corners. Faces are stood for by proxies in a k-d tree: every face's
centroid and, for the few faces of unusually large spread, the centroids of the 4**s pieces of
its s-fold midpoint subdivision, s chosen so that no piece's spread exceeds `radius`. Every
point of a face thus lies within `radius` of a proxy, and a face none of whose proxies lies
within c of a point is no closer than c - radius. Subdividing the few large faces keeps
`radius` near the typical spread, so one big face does not loosen the bound for every point.

A point visits its k nearest proxies (c_k: the k-th one's distance); `best` is the least exact
distance to their faces, measured only where a cheaper lower bound (the distance to the disk of
the proxy's spread about it, in its face's plane) does not already rule the face out. The point
is settled once best <= c_k - radius, since no face left unvisited can then be closer. A point
left unsettled then visits every proxy within best + radius (the tree counts them first), which
settles it.

Cost: a point near the surface, where meshes are compared, visits tens of proxies; a point far
from a fine mesh (the centre of a sphere) visits every proxy within its distance + radius, which
can be most of them. Memory: the index holds about 100 bytes per face; a query step holds
_PAIR_BUDGET (point, proxy) pairs, or one point's proxies within reach where those are more.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import TypedDict

import numpy as np
from scipy.spatial import cKDTree

_FACE_CHUNK = 1 << 18  # faces per step when computing per-face quantities: bounds temporaries
_PAIR_BUDGET = 1 << 19  # (point, proxy) pairs a query step holds: bounds memory
_FIRST_K = 8  # neighbours asked for first: settles most points on or very near a surface
_PROXIES_PER_FACE = 4  # most proxies per face, on average, spent on subdividing large faces
_DEGENERATE = 1e-12  # |ab x ac|^2 below this share of |ab|^2 |ac|^2: too thin for a plane
_ROUNDING = 1e-9  # relative slack on the proxy radius, for rounding in the tree's distances


class SurfaceDistance(TypedDict):
    mean: float  # symmetric mean: (mean_a_to_b + mean_b_to_a) / 2
    hausdorff: float  # the largest sampled distance, either way
    mean_a_to_b: float  # mean distance from samples of a to b
    mean_b_to_a: float  # mean distance from samples of b to a
    samples: int  # samples taken on each mesh


def surface_distance(
    a_vertices: np.ndarray,
    a_faces: np.ndarray,
    b_vertices: np.ndarray,
    b_faces: np.ndarray,
    samples: int = 100_000,
    seed: int = 0,
) -> SurfaceDistance:
    """Symmetric surface distance between meshes a and b, in the meshes' units.

    `samples` points are drawn uniformly by area on each surface (both with `seed`, so swapping
    a and b swaps the directions and nothing else) and their exact distances to the other mesh
    are taken. The means estimate the mean surface distance; being sampled, `hausdorff` is a
    lower bound of the true Hausdorff distance that tightens as `samples` grows.
    """
    if not isinstance(samples, int | np.integer) or samples < 1:
        raise ValueError(f"samples must be a positive integer, got {samples!r}")
    a_to_b = point_to_mesh(sample_surface(a_vertices, a_faces, samples, seed), b_vertices, b_faces)
    b_to_a = point_to_mesh(sample_surface(b_vertices, b_faces, samples, seed), a_vertices, a_faces)
    mean_a_to_b, mean_b_to_a = float(a_to_b.mean()), float(b_to_a.mean())
    return SurfaceDistance(
        mean=0.5 * (mean_a_to_b + mean_b_to_a),
        hausdorff=float(max(a_to_b.max(), b_to_a.max())),
        mean_a_to_b=mean_a_to_b,
        mean_b_to_a=mean_b_to_a,
        samples=int(samples),
    )


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, count: int, seed: int = 0
) -> np.ndarray:
    """[count, 3] points uniform by area on the mesh's surface; the same for the same seed."""
    vertices, faces = _check_mesh(vertices, faces)
    if not isinstance(count, int | np.integer) or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    cumulative = np.cumsum(_face_areas(vertices, faces))
    if not cumulative[-1] > 0:
        raise ValueError("the mesh has zero surface area: there is nothing to sample")
    rng = np.random.default_rng(seed)
    # side="right" never picks a zero-area face: its cumulative area equals its predecessor's
    face = np.searchsorted(cumulative, rng.random(count) * cumulative[-1], side="right")
    a, b, c = _corners(vertices, faces[np.minimum(face, len(faces) - 1)])
    u, v = rng.random((2, count, 1))
    outside = u + v > 1  # fold the far half of the parallelogram back onto the triangle
    u, v = np.where(outside, 1 - u, u), np.where(outside, 1 - v, v)
    return a + u * (b - a) + v * (c - a)


def point_to_mesh(
    points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, upper_bound: float = np.inf
) -> np.ndarray:
    """[N] float64 exact distance from each of `points` [N, 3] to the mesh's surface (the
    closest point of any of its faces), in the mesh's units, or `upper_bound` where it is
    larger. A finite bound keeps points far from the mesh cheap: they visit only the proxies
    within the bound (a recall within a tolerance needs no more)."""
    points = _check_points(points)
    vertices, faces = _check_mesh(vertices, faces)
    if not upper_bound > 0:
        raise ValueError(f"upper_bound must be positive, got {upper_bound!r}")
    distance = np.empty(len(points))
    if len(points):
        # a k-d tree's leaf order is spatially coherent: successive queries then share cache
        order = cKDTree(points).indices
        index = _build_index(vertices, faces)
        distance[order] = _distances(index, points[order], float(upper_bound))
    return distance


def _distances(index: _ProxyIndex, points: np.ndarray, upper_bound: float) -> np.ndarray:
    """[N] exact distance from each of `points` [N, 3] to the indexed mesh, at most
    `upper_bound`: every point visits its nearest proxies, and those left unsettled then every
    proxy within their reach (no farther than the bound)."""
    best = np.full(len(points), upper_bound)
    k = np.full(len(points), min(_FIRST_K, len(index.owner)))
    todo = np.arange(len(points))
    while todo.size:
        batches = list(_batches(todo, k))
        settled = [_visit(index, points, ids, best, int(k[ids[-1]])) for ids in batches]
        todo = np.concatenate(batches)[~np.concatenate(settled)]
        # one more than the proxies within reach settles a point; k grows in any case
        reach = (best[todo] + index.radius) * (1 + _ROUNDING)
        within = index.tree.query_ball_point(points[todo], reach, return_length=True)
        k[todo] = np.minimum(np.maximum(within, k[todo]) + 1, len(index.owner))
    return best


def closest_point_on_triangle(
    points: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """[..., 3] closest point of triangle (a, b, c) to each point; all four [..., 3], broadcast.

    Ericson's region test (Real-Time Collision Detection, 5.1.5), vectorised: the if-chain over
    the Voronoi regions of the corners, then the edges, then the face, becomes one np.select.
    Triangles too thin for the face weights to be trusted are treated as their three edges.
    """
    p, a, b, c = (np.asarray(x, np.float64) for x in (points, a, b, c))
    ab, ac = b - a, c - a
    d1, d2 = _dot(ab, p - a), _dot(ac, p - a)
    d3, d4 = _dot(ab, p - b), _dot(ac, p - b)
    d5, d6 = _dot(ab, p - c), _dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    regions = [
        (d1 <= 0) & (d2 <= 0),  # corner a
        (d3 >= 0) & (d4 <= d3),  # corner b
        (vc <= 0) & (d1 >= 0) & (d3 <= 0),  # edge ab
        (d6 >= 0) & (d5 <= d6),  # corner c
        (vb <= 0) & (d2 >= 0) & (d6 <= 0),  # edge ac
        (va <= 0) & (d4 >= d3) & (d5 >= d6),  # edge bc
    ]
    t_ab, t_ac = _ratio(d1, d1 - d3), _ratio(d2, d2 - d6)
    t_bc = _ratio(d4 - d3, (d4 - d3) + (d5 - d6))
    total = va + vb + vc  # |ab x ac|^2 in exact arithmetic
    v = np.select(regions, [0.0, 1.0, t_ab, 0.0, 0.0, 1 - t_bc], _ratio(vb, total))
    w = np.select(regions, [0.0, 0.0, 0.0, 1.0, t_ac, t_bc], _ratio(vc, total))
    closest = a + v[..., None] * ab + w[..., None] * ac
    thin = ~np.any(regions, axis=0) & (total <= _DEGENERATE * _dot(ab, ab) * _dot(ac, ac))
    if np.any(thin):
        p, a, b, c = (np.broadcast_to(x, closest.shape)[thin] for x in (p, a, b, c))
        closest[thin] = _closest_on_edges(p, a, b, c)
    return closest


@dataclass(frozen=True)
class _ProxyIndex:
    tree: cKDTree  # over the proxies [P, 3]
    owner: np.ndarray  # [P] the face each proxy stands for
    spread: np.ndarray  # [P] the spread of each proxy's piece of its face
    radius: float  # every point of a face lies within this of one of its proxies
    normal: np.ndarray  # [F, 3] unit normal of each face; 0 for a face too thin to have one
    vertices: np.ndarray  # [V, 3] float64
    faces: np.ndarray  # [F, 3]


def _build_index(vertices: np.ndarray, faces: np.ndarray) -> _ProxyIndex:
    """The k-d tree over every face's proxies (see the module docstring)."""
    centroid, spread, normal = _face_frames(vertices, faces)
    level = _subdivision_levels(spread)
    # a subdivided face keeps its centroid too: redundant, since its pieces cover it, but it
    # spares copying the centroids of all the faces that are not subdivided
    proxies, owner, pieces = [centroid], [np.arange(len(faces))], [spread]
    for s in np.unique(level[level > 0]):
        face = np.flatnonzero(level == s)
        weights = _subtriangle_centroids(int(s))  # [4**s, 3]
        proxies.append(np.einsum("tk,mkd->mtd", weights, vertices[faces[face]]).reshape(-1, 3))
        owner.append(np.repeat(face, len(weights)))
        pieces.append(np.repeat(spread[face] / 2.0**s, len(weights)))
    radius = float(np.max(spread / 2.0**level)) * (1 + _ROUNDING)
    tree = cKDTree(_joined(proxies), balanced_tree=False, compact_nodes=False)
    return _ProxyIndex(tree, _joined(owner), _joined(pieces), radius, normal, vertices, faces)


def _joined(parts: list[np.ndarray]) -> np.ndarray:
    return parts[0] if len(parts) == 1 else np.concatenate(parts)


def _visit(
    index: _ProxyIndex, points: np.ndarray, ids: np.ndarray, best: np.ndarray, k: int
) -> np.ndarray:
    """Lower `best[ids]` to the exact distance to the faces of each point's k nearest proxies;
    [len(ids)] bool: the point's answer is proven (no face left unvisited can be closer).

    The nearest proxy's face is measured first; the others only where their piece's lower
    bound could still beat it."""
    own = points[ids]
    reach = float(np.max(best[ids])) + index.radius  # inf on the first visit
    gap, proxy = index.tree.query(own, k=k, distance_upper_bound=reach * (1 + _ROUNDING))
    gap, proxy = gap.reshape(len(ids), k), proxy.reshape(len(ids), k)
    found = proxy < len(index.owner)  # the tree marks "none within reach" by its size
    nearest = np.full(len(ids), np.inf)
    nearest[found[:, 0]] = _face_distances(own[found[:, 0]], index, proxy[found[:, 0], 0])
    closest = np.minimum(best[ids], nearest)
    lower = np.full(gap.shape, np.inf)
    lower[found] = _lower_bounds(own[np.nonzero(found)[0]], index, proxy[found])
    measure = lower * (1 - _ROUNDING) < closest[:, None]
    measure[:, 0] = False
    distance = np.full(gap.shape, np.inf)
    distance[measure] = _face_distances(own[np.nonzero(measure)[0]], index, proxy[measure])
    best[ids] = np.minimum(closest, distance.min(axis=1))
    # gap[:, -1] is inf when fewer than k proxies lie within reach: every one of them was visited
    return (best[ids] <= gap[:, -1] - index.radius) | (k >= len(index.owner))


def _face_distances(points: np.ndarray, index: _ProxyIndex, proxy: np.ndarray) -> np.ndarray:
    """[M] exact distance from each of `points` [M, 3] to the face of its proxy of `proxy` [M]."""
    faces = index.faces[index.owner[proxy]]
    near = closest_point_on_triangle(points, *_corners(index.vertices, faces))
    return np.linalg.norm(points - near, axis=-1)


def _lower_bounds(points: np.ndarray, index: _ProxyIndex, proxy: np.ndarray) -> np.ndarray:
    """[M] a lower bound of the distance from each of `points` [M, 3] to the piece of face its
    proxy of `proxy` [M] stands for. The piece lies in its face's plane, within its spread of the
    proxy: h off the plane and rho from the proxy along it, it is no closer than
    sqrt(h^2 + max(rho - spread, 0)^2)."""
    offset = points - index.tree.data[proxy]
    height = np.abs(_dot(offset, index.normal[index.owner[proxy]]))
    along = np.sqrt(np.maximum(_dot(offset, offset) - height**2, 0.0))
    return np.hypot(height, np.maximum(along - index.spread[proxy], 0.0))


def _batches(ids: np.ndarray, k: np.ndarray) -> Iterator[np.ndarray]:
    """`ids` in order of `k[ids]`, in runs of at most _PAIR_BUDGET (point, proxy) pairs, a run
    asking each of its points for its last (largest) k."""
    order = ids[np.argsort(k[ids], kind="stable")]
    start = 0
    while start < len(order):
        pairs = np.arange(1, len(order) - start + 1) * k[order[start:]]
        stop = start + max(1, int(np.searchsorted(pairs, _PAIR_BUDGET, side="right")))
        yield order[start:stop]
        start = stop


def _subdivision_levels(spread: np.ndarray) -> np.ndarray:
    """[F] int subdivision level of each face: the least s with spread / 2**s <= a target radius,
    the target being the smallest of 2, 4, 8, ... times the median spread that keeps the proxy
    count within _PROXIES_PER_FACE per face. A mesh of like-sized faces is not subdivided."""
    largest = float(np.max(spread))
    # a floor on the target, for meshes whose median face is degenerate
    target = max(2.0 * float(np.median(spread)), largest / 2.0**10)
    while target < largest:
        level = np.ceil(np.log2(np.maximum(spread, target) / target)).astype(np.int64)
        if np.sum(4.0**level) <= _PROXIES_PER_FACE * len(spread):
            return level
        target *= 2.0
    return np.zeros(len(spread), np.int64)


def _subtriangle_centroids(level: int) -> np.ndarray:
    """[4**level, 3] barycentric weights (of a, b, c) of the centroids of the triangles of the
    level-fold midpoint subdivision: n**2 triangles for n = 2**level, n(n+1)/2 upright (corners
    (i, j), (i+1, j), (i, j+1) over n) and n(n-1)/2 inverted (corners (i+1, j), (i, j+1),
    (i+1, j+1) over n)."""
    n = 2**level
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    upright = np.stack([i[i + j <= n - 1] + 1 / 3, j[i + j <= n - 1] + 1 / 3], axis=-1)
    inverted = np.stack([i[i + j <= n - 2] + 2 / 3, j[i + j <= n - 2] + 2 / 3], axis=-1)
    bc = np.concatenate([upright, inverted]) / n
    return np.concatenate([1 - bc.sum(axis=1, keepdims=True), bc], axis=1)


def _closest_on_edges(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """[M, 3] closest point to each of `p` [M, 3] on the three edges of (a, b, c)."""
    candidates = np.stack([_closest_on_segment(p, s, e) for s, e in ((a, b), (b, c), (c, a))])
    nearest = np.argmin(np.linalg.norm(candidates - p, axis=-1), axis=0)
    return candidates[nearest, np.arange(len(p))]


def _closest_on_segment(p: np.ndarray, start: np.ndarray, end: np.ndarray) -> np.ndarray:
    """[M, 3] closest point to each of `p` on the segment start-end (a point, if they coincide)."""
    direction = end - start
    t = np.clip(_ratio(_dot(p - start, direction), _dot(direction, direction)), 0.0, 1.0)
    return start + t[..., None] * direction


def _face_frames(
    vertices: np.ndarray, faces: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """[F, 3] centroid of each face, [F] its spread (the largest distance from the centroid to a
    corner), [F, 3] its unit normal (0 where the face is too thin for one to be trusted)."""
    centroid, normal = np.empty((len(faces), 3)), np.empty((len(faces), 3))
    spread = np.empty(len(faces))
    for start, stop in _face_chunks(len(faces)):
        corners = vertices[faces[start:stop]]  # [f, 3, 3]
        middle = corners.mean(axis=1)
        gaps = _dot(corners - middle[:, None], corners - middle[:, None])
        centroid[start:stop], spread[start:stop] = middle, np.sqrt(gaps.max(axis=1))
        normal[start:stop] = _unit_normals(*(corners[:, i] - corners[:, 0] for i in (1, 2)))
    return centroid, spread, normal


def _unit_normals(ab: np.ndarray, ac: np.ndarray) -> np.ndarray:
    """[F, 3] unit normal of each face from its edges ab, ac; 0 where the face is so thin that
    the cross product's rounding could tilt it."""
    cross = np.cross(ab, ac)
    square = _dot(cross, cross)
    trusted = square > _DEGENERATE * _dot(ab, ab) * _dot(ac, ac)
    return cross * np.where(trusted, 1 / np.sqrt(np.where(trusted, square, 1.0)), 0.0)[:, None]


def _face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[F] area of each face."""
    area = np.empty(len(faces))
    for start, stop in _face_chunks(len(faces)):
        a, b, c = _corners(vertices, faces[start:stop])
        area[start:stop] = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=-1)
    return area


def _corners(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Corners a, b, c [F, 3] of each face."""
    return vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]


def _face_chunks(count: int) -> Iterator[tuple[int, int]]:
    for start in range(0, count, _FACE_CHUNK):
        yield start, min(start + _FACE_CHUNK, count)


def _dot(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    return np.einsum("...d,...d->...", x, y)


def _ratio(numerator: np.ndarray, denominator: np.ndarray) -> np.ndarray:
    """numerator / denominator, 0 where the denominator is 0 (a region that cannot hold)."""
    safe = np.where(denominator == 0, 1.0, denominator)
    return np.where(denominator == 0, 0.0, numerator / safe)


def _check_mesh(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The mesh as float64 vertices [V, 3] and integer faces [F, 3], or ValueError."""
    vertices, faces = np.asarray(vertices), np.asarray(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise ValueError(f"vertices must be [V, 3], got {vertices.shape}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be [F, 3], got {faces.shape}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must hold integer vertex indices, got dtype {faces.dtype}")
    if len(faces) == 0:
        raise ValueError("the mesh has no faces")
    if faces.min() < 0 or faces.max() >= len(vertices):
        raise ValueError(
            f"faces index vertices {faces.min()}..{faces.max()}, outside 0..{len(vertices) - 1}"
        )
    vertices = vertices.astype(np.float64, copy=False)
    if not np.all(np.isfinite(vertices)):
        raise ValueError("vertices must be finite")
    return vertices, faces


def _check_points(points: np.ndarray) -> np.ndarray:
    """The points as float64 [N, 3], or ValueError."""
    points = np.asarray(points, np.float64)
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must be [N, 3], got {points.shape}")
    if not np.all(np.isfinite(points)):
        raise ValueError("points must be finite")
    return points

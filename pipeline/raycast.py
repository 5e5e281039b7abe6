"""Ray casting against a triangle mesh with Embree (through `embreex`).

Terms: a mesh is `vertices` [V, 3] and `faces` [F, 3] (vertex indices); a ray is an origin and a
direction, both [3], in the mesh's units. `t` is the ray parameter of the first hit,
`hit = origin + t * direction`, so it is a distance when directions are unit vectors. The
`barycentric` weights (w0, w1, w2) of a hit belong to the face's three vertices in order:
`hit = w0 * v0 + w1 * v1 + w2 * v2`. Rays start at t = 0: a ray leaving a surface (a shadow ray)
must start a little off it.

Embree works in float32; inputs are converted, and rays are cast in chunks of bounded size on a
few threads (embreex releases the GIL), so memory stays bounded and all cores are used.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

# embreex reports a miss as tfar left at its initial value.
_FAR = np.float32(1e37)


@dataclass(frozen=True)
class RayHits:
    """The first hit of each of N rays."""

    face_id: np.ndarray  # [N] int32, -1 where the ray misses
    barycentric: np.ndarray  # [N, 3] float32 weights of the face's vertices; 0 on a miss
    t: np.ndarray  # [N] float32 ray parameter of the hit; inf on a miss

    @property
    def hit(self) -> np.ndarray:
        """[N] bool, True where the ray hit a face."""
        return self.face_id >= 0


class RayCaster:
    """First-hit and occlusion queries against one static triangle mesh.

    Args:
      vertices: [V, 3] vertex positions.
      faces: [F, 3] vertex indices of each triangle.
      chunk_size: rays per Embree call; bounds the temporary memory.
      threads: worker threads; default the machine's CPU count.
    """

    def __init__(
        self,
        vertices: np.ndarray,
        faces: np.ndarray,
        *,
        chunk_size: int = 1 << 18,
        threads: int | None = None,
    ):
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float32)
        self.faces = np.ascontiguousarray(faces, dtype=np.int32)
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be [V, 3], got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"faces must be a non-empty [F, 3], got {self.faces.shape}")
        self.chunk_size = int(chunk_size)
        self.threads = max(1, threads or os.cpu_count() or 1)
        self._scene = rtcore_scene.EmbreeScene()
        self._mesh = TriangleMesh(self._scene, self.vertices, self.faces)
        # embreex builds the BVH on the first query; do it here so threads never race on it.
        self._scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        """The first hit along each ray: origins [N, 3], directions [N, 3] or one shared [3]."""
        origins, directions = _ray_arrays(origins, directions)
        parts = self._map(self._cast_chunk, origins, directions)
        if not parts:
            return _no_hits()
        return RayHits(
            face_id=np.concatenate([p.face_id for p in parts]),
            barycentric=np.concatenate([p.barycentric for p in parts]),
            t=np.concatenate([p.t for p in parts]),
        )

    def occluded(
        self, origins: np.ndarray, directions: np.ndarray, max_t: float | np.ndarray = np.inf
    ) -> np.ndarray:
        """[N] bool: whether anything lies along each ray with t < `max_t` (scalar or [N]).

        Origins are [N, 3]; directions [N, 3] or one shared [3] (a directional light).
        """
        origins, directions = _ray_arrays(origins, directions)
        limits = np.broadcast_to(np.minimum(np.asarray(max_t, np.float32), _FAR), len(origins))
        parts = self._map(self._occluded_chunk, origins, directions, limits)
        return np.concatenate(parts) if parts else np.zeros(0, dtype=bool)

    def _map(self, fn, origins: np.ndarray, directions: np.ndarray, *rest: np.ndarray) -> list:
        """fn(origins, directions, *rest) over chunks of rays; a shared direction stays whole."""
        step = self.chunk_size
        shared = len(directions) == 1
        chunks = [
            [origins[s : s + step], directions if shared else directions[s : s + step]]
            + [a[s : s + step] for a in rest]
            for s in range(0, len(origins), step)
        ]
        if self.threads == 1 or len(chunks) <= 1:
            return [fn(*chunk) for chunk in chunks]
        with ThreadPoolExecutor(min(self.threads, len(chunks))) as pool:
            return list(pool.map(lambda chunk: fn(*chunk), chunks))

    def _cast_chunk(self, origins: np.ndarray, directions: np.ndarray) -> RayHits:
        out = self._scene.run(origins, directions, output=1)
        face_id = out["primID"].astype(np.int32)
        miss = face_id < 0
        u, v = out["u"], out["v"]
        # Embree's (u, v) weigh vertices 1 and 2; vertex 0 gets the rest.
        barycentric = np.stack([1.0 - u - v, u, v], axis=-1).astype(np.float32)
        barycentric[miss] = 0.0
        t = np.where(miss, np.float32(np.inf), out["tfar"]).astype(np.float32)
        face_id[miss] = -1
        return RayHits(face_id, barycentric, t)

    def _occluded_chunk(
        self, origins: np.ndarray, directions: np.ndarray, limits: np.ndarray
    ) -> np.ndarray:
        # embreex returns the blocking geometry's id, or -1 when the ray is free.
        ids = self._scene.run(origins, directions, dists=limits.copy(), query="OCCLUDED")
        return ids >= 0


def _ray_arrays(origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    origins = np.ascontiguousarray(np.reshape(origins, (-1, 3)), dtype=np.float32)
    directions = np.ascontiguousarray(np.reshape(directions, (-1, 3)), dtype=np.float32)
    # embreex reuses a single direction row for every ray.
    if len(directions) not in (1, len(origins)):
        raise ValueError(f"origins {origins.shape} and directions {directions.shape} differ")
    return origins, directions


def _no_hits() -> RayHits:
    return RayHits(np.zeros(0, np.int32), np.zeros((0, 3), np.float32), np.zeros(0, np.float32))

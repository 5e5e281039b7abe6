"""The one rasteriser: for a camera and a mesh, per pixel the face seen, its barycentrics, depth.

Terms: a `Raster` of an H x W image holds, for the ray through each pixel centre, `face_id`
[H, W] int32 (-1 where no face is hit), `barycentric` [H, W, 3] float32 (the weights of the
face's three vertices, in face order; 0 on a miss) and `depth` [H, W] float32 (distance along the
camera's +z axis to the hit, in scene units; +inf on a miss). Pixel centres are at (i + 0.5,
j + 0.5), as everywhere in Kiln (pipeline/rays.py).

The CPU backend casts one ray per pixel with Embree (pipeline/raycast.py): exact first hits, no
depth-buffer precision or coverage-rule artefacts, and the same answer a GPU rasteriser gives at
pixel centres. Sharding by view over Ray tasks is workers/rasterisation.py. Culling, appearance
fitting, fusion checks and evaluation all use this one implementation.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from pipeline.cameras import Camera
from pipeline.raycast import RayCaster
from pipeline.rays import camera_rays


@dataclass(frozen=True)
class Raster:
    """What one camera sees of a mesh, per pixel."""

    face_id: np.ndarray  # [H, W] int32, -1 where no face
    barycentric: np.ndarray  # [H, W, 3] float32
    depth: np.ndarray  # [H, W] float32, +inf where no face

    @property
    def covered(self) -> np.ndarray:
        """[H, W] bool, True where a face covers the pixel centre."""
        return self.face_id >= 0

    def seen_faces(self) -> np.ndarray:
        """The ids of the faces visible in this view, sorted and unique."""
        return np.unique(self.face_id[self.face_id >= 0])


def rasterise(caster: RayCaster, camera: Camera) -> Raster:
    """The raster of `camera` against the caster's mesh."""
    origins, dirs = camera_rays(camera)
    dirs = dirs.reshape(-1, 3)
    hits = caster.cast(origins.reshape(-1, 3), dirs)
    shape = (camera.height, camera.width)
    depth = hits.t * (dirs @ camera.forward).astype(np.float32)
    return Raster(
        face_id=hits.face_id.reshape(shape),
        barycentric=hits.barycentric.reshape(*shape, 3),
        depth=depth.reshape(shape).astype(np.float32),
    )


def rasterise_views(
    vertices: np.ndarray, faces: np.ndarray, cameras: Iterable[Camera], threads: int | None = None
) -> Iterator[Raster]:
    """The raster of each camera in turn, against one mesh (its BVH is built once)."""
    caster = RayCaster(vertices, faces, threads=threads)
    for camera in cameras:
        yield rasterise(caster, camera)


def depth_maps(vertices: np.ndarray, faces: np.ndarray, cameras) -> np.ndarray:
    """[V, H, W] float32 depth along each camera's z axis through every pixel centre; +inf
    where nothing is hit. All cameras must share one image size."""
    return np.stack([r.depth for r in rasterise_views(vertices, faces, cameras)])


def interpolate(raster: Raster, faces: np.ndarray, attributes: np.ndarray) -> np.ndarray:
    """Per-vertex `attributes` [V, C] at every covered pixel: [H, W, C], 0 where uncovered."""
    out = np.zeros((*raster.face_id.shape, attributes.shape[1]), attributes.dtype)
    covered = raster.covered
    corners = attributes[faces[raster.face_id[covered]]]  # [n, 3, C]
    out[covered] = np.einsum("nk,nkc->nc", raster.barycentric[covered], corners)
    return out

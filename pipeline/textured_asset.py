"""`TexturedAsset`: the finished BOG triplane + voxel appearance mesh, as exported and read back.

Terms: `vertices` [N, 3] float32 in the scene's normalised coordinates; `faces` [F, 3] uint32;
`planes` [3, P, P, C] uint8, the xy, xz and yz planes over contracted space, and `voxels`
[V, V, V, C] uint8, the low-resolution grid, both with C = volume_textures.CHANNELS in its
channel order and indexing (pipeline/volume_textures.py); `clear` [3] uint8, the colour of
pixels that hit nothing; `extras` JSON-able facts the file carries (the scene transform to world
coordinates, the training cameras).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.volume_textures import CHANNELS


@dataclass(frozen=True)
class TexturedAsset:
    vertices: np.ndarray
    faces: np.ndarray
    planes: np.ndarray
    voxels: np.ndarray
    clear: np.ndarray
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.vertices.ndim != 2 or self.vertices.shape[1] != 3:
            raise ValueError(f"vertices must be [N, 3], got {self.vertices.shape}")
        if self.faces.ndim != 2 or self.faces.shape[1] != 3:
            raise ValueError(f"faces must be [F, 3], got {self.faces.shape}")
        planes, voxels = self.planes.shape, self.voxels.shape
        if len(planes) != 4 or planes[0] != 3 or planes[1] != planes[2] or planes[3] != CHANNELS:
            raise ValueError(f"planes must be [3, P, P, {CHANNELS}], got {planes}")
        if len(voxels) != 4 or len(set(voxels[:3])) != 1 or voxels[3] != CHANNELS:
            raise ValueError(f"voxels must be [V, V, V, {CHANNELS}], got {voxels}")
        if self.clear.shape != (3,):
            raise ValueError(f"clear must be 3 values, got shape {self.clear.shape}")
        for name in ("planes", "voxels", "clear"):
            if getattr(self, name).dtype != np.uint8:
                raise ValueError(f"{name} must be uint8, got {getattr(self, name).dtype}")

    @property
    def triplane_resolution(self) -> int:
        return self.planes.shape[1]

    @property
    def voxel_resolution(self) -> int:
        return self.voxels.shape[0]

    def texels_float(self) -> tuple[np.ndarray, np.ndarray]:
        """(planes, voxels) as the GPU reads RGBA8 textures: value / 255, float32."""
        return (
            self.planes.astype(np.float32) / np.float32(255.0),
            self.voxels.astype(np.float32) / np.float32(255.0),
        )

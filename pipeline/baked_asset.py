"""`BakedAsset`: the finished per-vertex appearance mesh, as exported and as read back.

Terms: `vertices` [V, 3] float32 in the scene's normalised coordinates; `faces` [F, 3] uint32;
`near` [F] bool, True for faces that use all `NEAR_LOBES` lobes (pipeline/spherical_gaussians.py);
`codes` the 8-bit per-vertex attributes, a dict of uint8 arrays `diffuse` [V, 3], `mean`
[V, L, 3], `colour` [V, L, 3], `sharpness` [V, L] with L = NEAR_LOBES (far faces read lobe 0
only); `clear` [3] uint8, the colour of pixels that hit nothing; `extras` JSON-able facts the
file carries (decodings, bounds, the scene transform to world coordinates).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.spherical_gaussians import KEYS


@dataclass(frozen=True)
class BakedAsset:
    vertices: np.ndarray
    faces: np.ndarray
    near: np.ndarray
    codes: dict
    clear: np.ndarray
    extras: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        count = len(self.vertices)
        if (
            self.faces.ndim != 2
            or self.faces.shape[1] != 3
            or self.near.shape != (len(self.faces),)
        ):
            raise ValueError(f"faces {self.faces.shape} and near {self.near.shape} disagree")
        if set(self.codes) != set(KEYS):
            raise ValueError(f"codes must hold {KEYS}, got {tuple(self.codes)}")
        for key, value in self.codes.items():
            if value.dtype != np.uint8 or len(value) != count:
                raise ValueError(f"codes[{key!r}] must be uint8 with {count} rows")

    def codes_float(self) -> dict:
        """The codes as the GPU reads uint8 normalised attributes: value / 255."""
        return {key: value.astype(np.float32) / 255.0 for key, value in self.codes.items()}

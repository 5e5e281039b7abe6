"""The trained opacity grid as a plain function of voxels, for scoring and inspection.

`GridOpacity` wraps the grid's parameters and static spec into a picklable callable
(voxels [n, 3] int -> alpha [n] float32, numpy in and out), like sdf_grid.FieldSdf for the
SDF: voxels go through one jitted function in fixed-size chunks.
"""

from __future__ import annotations

from functools import partial

import jax
import numpy as np

from pipeline.opacity_field import OpacityFieldSpec, voxel_opacity
from pipeline.sdf_grid import map_in_chunks


@partial(jax.jit, static_argnums=1)
def _alpha(params, spec: OpacityFieldSpec, voxels):
    return voxel_opacity(params, spec, voxels)[0]


class GridOpacity:
    """alpha of the opacity grid (params of a trained opacity field) at voxels."""

    def __init__(self, params: dict, spec: OpacityFieldSpec, chunk: int = 1 << 16):
        self.params = jax.tree_util.tree_map(np.asarray, params)
        self.spec = spec
        self.chunk = chunk

    def __call__(self, voxels: np.ndarray) -> np.ndarray:
        voxels = np.asarray(voxels, np.int32).reshape(-1, 3)
        return map_in_chunks(partial(_alpha, self.params, self.spec), voxels, self.chunk)

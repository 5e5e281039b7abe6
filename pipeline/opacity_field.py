"""BOG's opacity grid: an opacity alpha in [0, 1] and a view-dependent colour per voxel.

The grid (voxel_traversal.py) has R^3 voxels over contracted space [-2, 2]^3; it is never
stored: an MLP on a multiresolution hash encoding (hash_encoding.py, the grid seeing
`(z + 2) / 4`) predicts each voxel's values at the voxel's centre, so opacity and colour are
piecewise constant per voxel by construction.

`alpha = sigmoid(LOGIT_SCALE * raw + INITIAL_LOGIT)`. The grid starts nearly transparent
(alpha ~ 0.02), so early rays see through the whole proposal band and every voxel near a
surface gets gradient. The scale of 10 lets Adam's bounded steps carry a voxel's logit from
-4 to the +5 of an opaque voxel within a short schedule: at scale 1 a `tiny`-length run ends
as a fog of faint voxels (alpha ~ 0.05 over the whole proposal band, 54 % of the composited
weight from 0.05 < alpha < 0.95) where scale 10 ends with one opaque voxel per ray (2 %; both
with the output bias the MLP then had, see below).

The opacity MLP has no biases (BakedSDF's SDF MLP, sdf_field.init_sdf_mlp, for the same
reason): the hash features start near zero, so an output bias shifts every voxel's logit at
once, and Adam moves it at its full step (times the scale of 10). On the unbounded sample the
rays that must become opaque outvoted the rest on that one offset within the first steps and
the whole grid turned opaque (every ray ending in its first voxel, 16.5 dB). Without biases a
voxel's logit changes only where the hash grid changes.

Colour: a small MLP of the voxel's feature and the view direction's SH (view_colour.py).
BakedSDF's reflected-specular branch needs a normal, and a binary opacity grid has none to
differentiate (its gradient is zero inside every voxel).

Params are a dict pytree {"grid": hash tables, "opacity": MLP, "colour": view_colour MLP}.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline.hash_encoding import HashGridSpec, encode, feature_dim, init_hash_tables
from pipeline.sdf_field import apply_sdf_mlp, init_sdf_mlp
from pipeline.view_colour import init_view_colour, view_colour
from pipeline.voxel_traversal import voxel_centre

INITIAL_LOGIT = -4.0
LOGIT_SCALE = 10.0


@dataclass(frozen=True)
class OpacityFieldSpec:
    """Static architecture of an opacity grid (hashable: a jit static argument)."""

    grid: HashGridSpec
    resolution: int = 2048
    hidden: int = 64
    depth: int = 2
    bottleneck: int = 15
    colour_hidden: int = 64
    sh_degree: int = 4


def init_opacity_field(key, spec: OpacityFieldSpec) -> dict:
    k_grid, k_mlp, k_colour = jax.random.split(key, 3)
    sizes = (feature_dim(spec.grid), *([spec.hidden] * spec.depth), 1 + spec.bottleneck)
    return {
        "grid": init_hash_tables(k_grid, spec.grid),
        "opacity": init_sdf_mlp(k_mlp, sizes),
        "colour": init_view_colour(k_colour, spec.bottleneck, spec.colour_hidden, spec.sh_degree),
    }


def voxel_opacity(params: dict, spec: OpacityFieldSpec, voxel):
    """alpha [...] in (0, 1) and the feature [..., bottleneck] of voxels [..., 3] (int)."""
    z = voxel_centre(voxel, spec.resolution)
    out = apply_sdf_mlp(params["opacity"], encode(params["grid"], (z + 2.0) / 4.0, spec.grid))
    return jax.nn.sigmoid(LOGIT_SCALE * out[..., 0] + INITIAL_LOGIT), out[..., 1:]


def voxel_colour(params: dict, spec: OpacityFieldSpec, feature, dirs) -> jnp.ndarray:
    """[..., 3] the voxels' colours seen along unit directions [..., 3]."""
    return view_colour(params["colour"], feature, dirs, spec.sh_degree)

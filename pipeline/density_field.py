"""Zip-NeRF's density field (BOG's proposal stage): density and colour from a hash grid.

Terms: `z` are contracted points (contraction.py), |z| < 2; the hash grid sees `(z + 2) / 4`.
`sigma = softplus(raw + DENSITY_BIAS)` per unit length (mip-NeRF 360's activation and bias:
the field starts nearly empty, and softplus keeps the gradient alive where it is). A proposal
level is the same field without colour and with a smaller grid and MLP.

Params are a dict pytree {"grid": hash tables, "density": MLP, "colour": view_colour MLP};
`DensityFieldSpec` holds the static shapes (hashable, a jit static argument).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline.hash_encoding import HashGridSpec, encode, feature_dim, init_hash_tables
from pipeline.mlp import apply_mlp, init_mlp
from pipeline.view_colour import init_view_colour

DENSITY_BIAS = -1.0


@dataclass(frozen=True)
class DensityFieldSpec:
    """Static architecture of a density field (a proposal level has `colour=False`)."""

    grid: HashGridSpec
    hidden: int = 64
    depth: int = 2
    bottleneck: int = 15
    colour: bool = True
    colour_hidden: int = 64
    sh_degree: int = 4


def init_density_field(key, spec: DensityFieldSpec) -> dict:
    k_grid, k_mlp, k_colour = jax.random.split(key, 3)
    out = 1 + (spec.bottleneck if spec.colour else 0)
    sizes = (feature_dim(spec.grid), *([spec.hidden] * spec.depth), out)
    params = {"grid": init_hash_tables(k_grid, spec.grid), "density": init_mlp(k_mlp, sizes)}
    if spec.colour:
        params["colour"] = init_view_colour(
            k_colour, spec.bottleneck, spec.colour_hidden, spec.sh_degree
        )
    return params


def density_and_features(params: dict, spec: DensityFieldSpec, z: jnp.ndarray):
    """sigma [...] (>= 0) and the feature [..., bottleneck] (empty for a proposal level)."""
    out = apply_mlp(params["density"], encode(params["grid"], (z + 2.0) / 4.0, spec.grid))
    return jax.nn.softplus(out[..., 0] + DENSITY_BIAS), out[..., 1:]

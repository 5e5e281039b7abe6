"""View-dependent colour as a small MLP: a field's feature and the view direction's SH to RGB.

The colour branch of Zip-NeRF's density field and of BOG's opacity grid (BakedSDF's field has
its own diffuse + reflected-specular branches, which need the SDF's normal; an opacity grid has
no normal field to reflect about). `rgb = sigmoid(MLP([feature, SH_degree(d)]))`, one hidden
swish layer; `d` are unit view directions (camera to point).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from pipeline.mlp import Params, apply_mlp, init_mlp
from pipeline.spherical_harmonics import sh_encode


def init_view_colour(key, feature: int, hidden: int, sh_degree: int) -> Params:
    """The colour MLP's layers for a `feature`-wide input plus sh_degree^2 SH values."""
    return init_mlp(key, (feature + sh_degree**2, hidden, 3))


def view_colour(params: Params, feature, dirs, sh_degree: int) -> jax.Array:
    """[..., 3] colours in (0, 1) of features [..., B] seen along unit directions [..., 3]."""
    return jax.nn.sigmoid(
        apply_mlp(params, jnp.concatenate([feature, sh_encode(dirs, sh_degree)], -1))
    )

"""Small multilayer perceptrons as plain pytrees: a list of {"w": [in, out], "b": [out]} layers.

Hidden layers use swish (BakedSDF's activation: smooth, so the eikonal loss's second
derivatives are well behaved); the output layer is linear. `init_mlp` uses He-uniform weights;
`last_scale` shrinks the output layer so a network can start as a small residual.
"""

from __future__ import annotations

from collections.abc import Sequence

import jax
import jax.numpy as jnp

Params = list[dict[str, jnp.ndarray]]


def init_mlp(key, sizes: Sequence[int], last_scale: float = 1.0) -> Params:
    """Layers for widths `sizes` = (in, hidden..., out)."""
    keys = jax.random.split(key, len(sizes) - 1)
    layers = []
    for index, (k, fan_in, fan_out) in enumerate(zip(keys, sizes[:-1], sizes[1:], strict=True)):
        limit = jnp.sqrt(6.0 / fan_in)
        if index == len(sizes) - 2:
            limit = limit * last_scale
        w = jax.random.uniform(k, (fan_in, fan_out), minval=-limit, maxval=limit)
        layers.append({"w": w, "b": jnp.zeros(fan_out)})
    return layers


def apply_mlp(params: Params, x: jnp.ndarray) -> jnp.ndarray:
    """[..., in] -> [..., out]."""
    for layer in params[:-1]:
        x = jax.nn.swish(x @ layer["w"] + layer["b"])
    return x @ params[-1]["w"] + params[-1]["b"]

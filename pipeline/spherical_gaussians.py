"""Per-vertex spherical-Gaussian appearance (BakedSDF "Appearance"), as the viewer evaluates it.

Terms: a vertex stores a diffuse colour `c_d` and L lobes, each a unit mean `mu`, an RGB colour
`c >= 0` and a sharpness `lambda > 0`. Seen along the unit view direction `d` (camera to
surface), the colour is

    c_d + sum_i c_i exp(lambda_i (mu_i . d - 1)),   clipped to [0, 1].

BakedSDF gives vertices inside the unit ball (|x| <= 1, the foreground) 3 lobes and the rest 1;
here a face is near when all its vertices are, and a pixel on a far face uses lobe 0 only, so a
vertex shared by both kinds renders the same lobe 0 in either.

Every attribute is stored as 8-bit unsigned normalised codes `u` in [0, 1] (glTF's uint8
normalised vertex attributes), interpolated across a face as the GPU interpolates them, then
decoded per pixel (`decode`):
    c_d = u,   c = u,   mu = normalise(2 u - 1),
    lambda = exp(log(SHARPNESS_MIN) + u (log(SHARPNESS_MAX) - log(SHARPNESS_MIN))).
The decodings go into the exported file's `extras`, and the viewer's shader does the same.
Shapes: codes are a dict of `diffuse` [..., 3], `mean` [..., L, 3], `colour` [..., L, 3],
`sharpness` [..., L]; directions [..., 3].
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

NEAR_LOBES, FAR_LOBES = 3, 1
SHARPNESS_MIN, SHARPNESS_MAX = 0.5, 128.0
NEAR_RADIUS = 1.0  # BakedSDF: |x| <= 1 gets 3 lobes
KEYS = ("diffuse", "mean", "colour", "sharpness")

DECODINGS = {
    "diffuse": "u",
    "sg_color": "u",
    "sg_mean": "normalize(2 u - 1)",
    "sg_scale": f"exp(log({SHARPNESS_MIN}) + u (log({SHARPNESS_MAX}) - log({SHARPNESS_MIN})))",
}


def decode(codes: dict) -> dict:
    """Codes in [0, 1] -> diffuse [..., 3], mean (unit) [..., L, 3], colour [..., L, 3],
    sharpness [..., L]."""
    mean = 2.0 * codes["mean"] - 1.0
    mean = mean / jnp.maximum(jnp.linalg.norm(mean, axis=-1, keepdims=True), 1e-6)
    log_lo, log_hi = np.log(SHARPNESS_MIN), np.log(SHARPNESS_MAX)
    return {
        "diffuse": codes["diffuse"],
        "mean": mean,
        "colour": codes["colour"],
        "sharpness": jnp.exp(log_lo + codes["sharpness"] * (log_hi - log_lo)),
    }


def shade(codes: dict, dirs: jnp.ndarray, lobe_mask: jnp.ndarray) -> jnp.ndarray:
    """RGB [..., 3] in [0, 1] for interpolated `codes` seen along unit `dirs` [..., 3];
    `lobe_mask` [..., L] is 1 for the lobes a pixel uses (all for near faces, lobe 0 for far)."""
    sg = decode(codes)
    cosine = jnp.einsum("...lc,...c->...l", sg["mean"], dirs)
    weight = jnp.exp(sg["sharpness"] * (cosine - 1.0)) * lobe_mask
    rgb = sg["diffuse"] + jnp.einsum("...l,...lc->...c", weight, sg["colour"])
    return jnp.clip(rgb, 0.0, 1.0)


def interpolate(vertex_codes: dict, corners: jnp.ndarray, barycentric: jnp.ndarray) -> dict:
    """Per-vertex codes at pixels: `corners` [N, 3] vertex ids of each pixel's face,
    `barycentric` [N, 3] weights -> codes [N, ...]."""
    return {
        key: jnp.einsum("nk,nk...->n...", barycentric, value[corners])
        for key, value in vertex_codes.items()
    }


def near_faces(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[F] bool: faces whose three vertices lie in the unit ball (3 lobes)."""
    inside = np.linalg.norm(vertices, axis=1) <= NEAR_RADIUS
    return inside[faces].all(axis=1)


def lobe_mask(near: jnp.ndarray, lobes: int = NEAR_LOBES) -> jnp.ndarray:
    """[..., lobes] float mask: every lobe where `near`, lobe 0 only elsewhere."""
    first = jnp.arange(lobes) < FAR_LOBES
    return jnp.where(near[..., None], True, first).astype(jnp.float32)

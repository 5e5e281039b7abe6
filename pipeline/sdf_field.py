"""BakedSDF's field: a signed distance f(z) in contracted space, VolSDF density, and colour.

Terms: `z` are contracted points (contraction.py), |z| < 2; the hash grid sees `(z + 2) / 4` in
[0, 1]^3. `f` is the signed distance, negative inside; the surface is f = 0.
Density (VolSDF): `sigma = (1 / beta) * Psi_beta(-f)`, Psi_beta the zero-mean Laplace CDF of
scale beta, so density is 1/beta deep inside, 1/(2 beta) on the surface, ~0 outside.
Colour: a diffuse branch of the geometry feature plus a specular branch of the feature, the
direction reflected about the normal `n = grad f / |grad f|` and `n . d`; `rgb = sigmoid(diffuse
+ specular)` (logits), so the diffuse colour alone is `sigmoid(diffuse)`.

Geometric initialisation: f = f0(z) + residual, the residual network's output layer started
near zero, so training starts from a known shape with |grad f| = 1 (the role of the sphere
initialisation of SAL / VolSDF, for a hash-grid field): f0 = |z| - r0, a ball; for unbounded
scenes the union with a dome beyond |z| = r1 (min(|z| - r0, r1 - |z|)), so that rays towards
the background also start on a surface.

Params are a dict pytree: {"grid": hash tables, "sdf": MLP without biases (init_sdf_mlp),
"diffuse": MLP, "specular": MLP};
`SdfFieldSpec` holds the static shapes (hashable, so it can be a jit static argument).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline.hash_encoding import (
    HashGridSpec,
    encode,
    encode_with_jacobian,
    feature_dim,
    init_hash_tables,
)
from pipeline.mlp import Params, apply_mlp, init_mlp
from pipeline.point_shape import distance_grid, sample_grid
from pipeline.spherical_harmonics import sh_encode


@dataclass(frozen=True)
class SdfFieldSpec:
    """Static architecture of an SDF field (a proposal field has `colour=False`)."""

    grid: HashGridSpec
    hidden: int = 64
    depth: int = 2
    bottleneck: int = 15
    sphere_radius: float = 0.5
    shell_radius: float | None = None  # unbounded scenes: also start with a dome at this |z|
    # > 0: the starting shape (in place of the ball) is read from a grid of this many points
    # per axis, params["shape"], not trained: the sparse points' neighbourhood (point_shape.py)
    shape_grid: int = 0
    colour: bool = True
    colour_hidden: int = 64
    sh_degree: int = 4


def init_sdf_field(key, spec: SdfFieldSpec) -> dict:
    """Parameters of a field that starts as the sphere |z| = sphere_radius."""
    k_grid, k_sdf, k_diff, k_spec = jax.random.split(key, 4)
    out = 1 + (spec.bottleneck if spec.colour else 0)
    sizes = (feature_dim(spec.grid), *([spec.hidden] * spec.depth), out)
    params = {"grid": init_hash_tables(k_grid, spec.grid), "sdf": init_sdf_mlp(k_sdf, sizes)}
    if spec.shape_grid:  # the ball, until `with_point_shape` puts the points' shape in
        params["shape"] = jnp.asarray(distance_grid(None, spec.shape_grid, 0.0, spec.sphere_radius))
    if spec.colour:
        directional = spec.sh_degree**2 + 1  # reflected direction's SH, and n . d
        params["diffuse"] = init_mlp(k_diff, (spec.bottleneck, spec.colour_hidden, 3))
        params["specular"] = init_mlp(
            k_spec, (spec.bottleneck + directional, spec.colour_hidden, 3), last_scale=0.1
        )
    return params


def init_sdf_mlp(key, sizes) -> Params:
    """The SDF MLP's layers: weights only, the output layer near zero (a small residual).

    No biases (as Instant-NGP's fully fused MLPs). The hash features start near zero, so a
    bias would add the same amount to f everywhere, and Adam moves a parameter at its full
    step size however small its gradient: on an unbounded scene the rays whose surface is
    nearer than the far dome (the ground) outvote the sky's rays on that one shared offset,
    the ball grows, the dome closes in past the cameras, and every ray then ends at the near
    plane. Without biases the residual is a function of the grid's features alone, zero where
    they are zero, so f changes where the hash grid changes: locally.
    """
    return [{"w": layer["w"]} for layer in init_mlp(key, sizes, 1e-3)]


def apply_sdf_mlp(layers: Params, x: jnp.ndarray) -> jnp.ndarray:
    """[..., in] -> [..., out]: swish hidden layers, linear output, no biases."""
    for layer in layers[:-1]:
        x = jax.nn.swish(x @ layer["w"])
    return x @ layers[-1]["w"]


def sdf_and_features(params: dict, spec: SdfFieldSpec, z: jnp.ndarray):
    """f [...] and the geometry feature [..., bottleneck] (empty for a proposal field)."""
    # The hash grid clamps to [0, 1]^3 itself (per axis, gradient 0 along a clamped axis).
    out = apply_sdf_mlp(params["sdf"], encode(params["grid"], (z + 2.0) / 4.0, spec.grid))
    return _initial_sdf(z, spec, params) + out[..., 0], out[..., 1:]


def _initial_sdf(z: jnp.ndarray, spec: SdfFieldSpec, params: dict) -> jnp.ndarray:
    """The field's starting shape: a ball of `sphere_radius` (or, with `shape_grid`, the
    shape in params["shape"], held fixed), and for unbounded scenes the union with everything
    beyond `shell_radius` (a dome in contracted space standing for the far background, which
    then has a surface to learn from). The ball and the dome are exact distances."""
    radius = jnp.sqrt(jnp.sum(z * z, axis=-1) + 1e-12)
    if spec.shape_grid:
        ball = sample_grid(jax.lax.stop_gradient(params["shape"]), z)
    else:
        ball = radius - spec.sphere_radius
    if spec.shell_radius is None:
        return ball
    return jnp.minimum(ball, spec.shell_radius - radius)


def sdf_with_gradient(params: dict, spec: SdfFieldSpec, z: jnp.ndarray):
    """f [...], features [..., B] and grad_z f [..., 3].

    The gradient is assembled by the chain rule from the hash grid's closed-form x-Jacobian
    (hash_encoding.encode_with_jacobian), the MLP's vector-Jacobian product and the initial
    shape's gradient, instead of reverse-mode autodiff through the grid: the eikonal loss then
    differentiates it w.r.t. the tables with a first-order pass (several times cheaper on CPU).
    """
    encoded, jacobian = encode_with_jacobian(params["grid"], (z + 2.0) / 4.0, spec.grid)
    out, mlp_vjp = jax.vjp(lambda e: apply_sdf_mlp(params["sdf"], e), encoded)
    (d_encoded,) = mlp_vjp(jnp.zeros_like(out).at[..., 0].set(1.0))
    # The grid input is (z + 2) / 4, hence the 1/4; the Jacobian is 0 along clamped axes.
    grid_grad = 0.25 * jnp.einsum("...k,...ki->...i", d_encoded, jacobian)
    init_grad = jax.grad(lambda zz: jnp.sum(_initial_sdf(zz, spec, params)))(z)
    return _initial_sdf(z, spec, params) + out[..., 0], out[..., 1:], init_grad + grid_grad


def laplace_density(f: jnp.ndarray, beta) -> jnp.ndarray:
    """VolSDF density (1 / beta) * Psi_beta(-f), written to be finite for any f."""
    s = -f / beta
    # Psi(s) = 0.5 exp(s) for s <= 0, 1 - 0.5 exp(-s) otherwise; exp only of non-positive values.
    psi = jnp.where(s <= 0, 0.5 * jnp.exp(jnp.minimum(s, 0.0)), 1.0 - 0.5 * jnp.exp(-jnp.abs(s)))
    return psi / beta


def annealed_beta(progress, beta_0: float, beta_1: float):
    """BakedSDF's schedule beta_t = beta_0 (1 + (beta_0 - beta_1) / beta_1 * t^0.8)^-1.

    `progress` t in [0, 1] is the fraction of training done: beta_0 at 0, beta_1 at 1.
    """
    t = jnp.clip(progress, 0.0, 1.0)
    return beta_0 / (1.0 + (beta_0 - beta_1) / beta_1 * t**0.8)


def reflect(view_dirs: jnp.ndarray, normals: jnp.ndarray) -> jnp.ndarray:
    """[..., 3] the direction towards the camera (-view_dirs) reflected about unit normals."""
    towards_camera = -view_dirs
    return 2.0 * jnp.sum(towards_camera * normals, -1, keepdims=True) * normals - towards_camera


def colour_logits(params: dict, spec: SdfFieldSpec, feat, normals, view_dirs):
    """Diffuse and specular logits [..., 3] each; rgb = sigmoid(diffuse + specular)."""
    diffuse = apply_mlp(params["diffuse"], feat)
    reflected = reflect(view_dirs, normals)
    n_dot_d = jnp.sum(normals * view_dirs, axis=-1, keepdims=True)
    specular_in = jnp.concatenate([feat, sh_encode(reflected, spec.sh_degree), n_dot_d], -1)
    return diffuse, apply_mlp(params["specular"], specular_in)


def safe_normalize(v: jnp.ndarray) -> jnp.ndarray:
    """[..., 3] unit vectors; a zero vector stays finite (becomes ~0)."""
    return v / jnp.sqrt(jnp.sum(v * v, axis=-1, keepdims=True) + 1e-12)

"""Hash encoding: brute-force agreement, exact vertices, continuity, gradients, jit and vmap,
and the closed-form Jacobian of `encode_with_jacobian` against autodiff."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pipeline.errors import ConfigError
from pipeline.hash_encoding import (
    HashGridSpec,
    encode,
    encode_with_jacobian,
    feature_dim,
    init_hash_tables,
)

# Powers of two (4, 8, 16, 32): vertices i / N are exact in float32. Levels 0-1 dense, 2-3 hashed.
POW2_SPEC = HashGridSpec(levels=4, log2_table_size=10, min_resolution=4, max_resolution=32)
# Irregular resolutions (3, 5, 10, 19, 37), 3 features. Levels 0-1 dense, 2-4 hashed.
ODD_SPEC = HashGridSpec(
    levels=5, log2_table_size=9, features=3, min_resolution=3, max_resolution=37
)
SPECS = pytest.mark.parametrize("spec", [POW2_SPEC, ODD_SPEC], ids=["pow2", "odd"])


def random_tables(spec: HashGridSpec, seed: int = 0) -> jax.Array:
    """Entries of order 1, so that agreement to 1e-6 means something (the real init is 1e-4)."""
    shape = (sum(spec.table_sizes), spec.features)
    return jnp.asarray(np.random.default_rng(seed).uniform(-1, 1, shape), jnp.float32)


def scalar_head(spec: HashGridSpec) -> jax.Array:
    """A fixed linear read-out, standing in for the MLP on top of the encoding."""
    return jnp.asarray(np.random.default_rng(1).normal(size=feature_dim(spec)), jnp.float32)


def brute_force_row(vertex: tuple[int, int, int], level: int, spec: HashGridSpec) -> int:
    """Row of the flat table for a vertex, from the definition, with unbounded Python ints."""
    n, size = spec.resolutions[level], spec.table_sizes[level]
    i, j, k = vertex
    if (n + 1) ** 3 <= size:
        local = i + (n + 1) * (j + (n + 1) * k)
    else:
        # Low bits of products and XOR do not depend on high bits: mod 2^T of the unbounded
        # ints equals mod 2^T of the wrapped uint32 ones.
        local = ((i * 1) ^ (j * 2654435761) ^ (k * 805459861)) % size
    return sum(spec.table_sizes[:level]) + local


def brute_force_encode(tables: np.ndarray, points: np.ndarray, spec: HashGridSpec) -> np.ndarray:
    """Loops over points, levels and the 8 corners, in float64."""
    out = np.zeros((len(points), feature_dim(spec)))
    f = spec.features
    for p, point in enumerate(np.clip(points, 0, 1)):
        for level, n in enumerate(spec.resolutions):
            pos = point * n
            lower = np.minimum(np.floor(pos), n - 1).astype(int)
            frac = pos - lower
            for corner in np.ndindex(2, 2, 2):
                weight = np.prod(np.where(corner, frac, 1 - frac))
                row = brute_force_row(tuple(int(v) for v in lower + corner), level, spec)
                out[p, level * f : (level + 1) * f] += weight * tables[row]
    return out


def lattice_points(rng: np.random.Generator, low: float, high: float, count: int) -> np.ndarray:
    """Random multiples of 2^-12: x * N is exact in float32 for N < 2^11, so the comparison
    checks indexing and interpolation, not how XLA rounds the position (it may use an FMA)."""
    return np.round(rng.uniform(low, high, (count, 3)) * 4096) / 4096


@SPECS
def test_encode_matches_brute_force(spec):
    tables = random_tables(spec)
    rng = np.random.default_rng(2)
    corners = np.array(list(np.ndindex(2, 2, 2)), float)
    points = np.concatenate(
        [lattice_points(rng, 0, 1, 300), lattice_points(rng, -0.3, 1.3, 50), corners]
    )
    expected = brute_force_encode(np.asarray(tables), points, spec)
    got = encode(tables, jnp.asarray(points, jnp.float32), spec)
    np.testing.assert_allclose(got, expected, atol=1e-6)


def test_specs_have_dense_and_hashed_levels():
    for spec in (POW2_SPEC, ODD_SPEC):
        dense = [(n + 1) ** 3 <= t for n, t in zip(spec.resolutions, spec.table_sizes, strict=True)]
        assert any(dense) and not all(dense)


def test_vertex_encoding_is_the_table_row():
    spec, f = POW2_SPEC, POW2_SPEC.features
    tables = random_tables(spec)
    rng = np.random.default_rng(3)
    for level, n in enumerate(spec.resolutions):
        vertices = np.concatenate([rng.integers(0, n + 1, (60, 3)), [[0, 0, 0], [n, n, n]]])
        got = encode(tables, jnp.asarray(vertices / n, jnp.float32), spec)
        rows = [brute_force_row(tuple(int(c) for c in v), level, spec) for v in vertices]
        np.testing.assert_array_equal(got[:, level * f : (level + 1) * f], tables[np.array(rows)])


@SPECS
def test_encoding_is_continuous_across_cell_faces(spec):
    tables = random_tables(spec)
    rng = np.random.default_rng(4)
    # Along an axis, level l changes by at most N_l * 2 max|table| per unit length.
    lipschitz = max(spec.resolutions) * 2 * float(jnp.max(jnp.abs(tables)))
    eps = 1e-4
    points, steps = [], []
    for n in spec.resolutions:
        for axis in range(3):
            base = rng.uniform(0, 1, (20, 3))
            base[:, axis] = rng.integers(1, n, 20) / n
            points.append(base)
            steps.append(np.broadcast_to(np.eye(3)[axis] * eps, base.shape))
    points, steps = np.concatenate(points), np.concatenate(steps)
    below = encode(tables, jnp.asarray(points - steps, jnp.float32), spec)
    above = encode(tables, jnp.asarray(points + steps, jnp.float32), spec)
    assert float(jnp.max(jnp.abs(above - below))) <= 2 * eps * lipschitz * 1.05 + 1e-5


def special_points(spec: HashGridSpec) -> jax.Array:
    """Random lattice points, vertices of every level (so points on cell faces), the cube's
    corners, and, last, `OUTSIDE`."""
    rng = np.random.default_rng(5)
    random = lattice_points(rng, 0, 1, 50)
    vertices = [rng.integers(0, n + 1, (10, 3)) / n for n in spec.resolutions]
    corners = np.array(list(np.ndindex(2, 2, 2)), float)
    return jnp.asarray(np.concatenate([random, *vertices, corners, OUTSIDE]), jnp.float32)


# Points outside the cube, and which of their coordinates are clamped.
OUTSIDE = np.array([[-0.5, 0.5, 0.5], [1.5, 1.0, 0.0], [2.0, -1.0, 0.3], [0.2, 0.7, 1.01]])
CLAMPED = (OUTSIDE < 0) | (OUTSIDE > 1)


def eikonal_loss(grad_f: jax.Array) -> jax.Array:
    """Mean of (|grad f| - 1)^2 over points, `grad_f` `[P, 3]`."""
    return jnp.mean((jnp.linalg.norm(grad_f, axis=-1) - 1) ** 2)


@functools.cache
def autodiff_derivatives(spec: HashGridSpec) -> dict[str, jax.Array]:
    """`encode` at `special_points`, and derivatives by autodiff through it, what training uses
    today: the field's x-gradient `[P, 3]`, its table gradient, and the eikonal loss's table
    gradient (a second derivative).

    Cached, so that the tests reading them compile the second-order pass once per spec.
    """
    tables, head, points = random_tables(spec), scalar_head(spec), special_points(spec)

    def field(t, x):
        return encode(t, x, spec) @ head

    grad_x = jax.vmap(jax.grad(field, argnums=1), in_axes=(None, 0))
    return jax.jit(
        lambda t: {
            "features": encode(t, points, spec),
            "grad_x": grad_x(t, points),
            "grad_tables": jax.grad(lambda t: jnp.sum(field(t, points)))(t),
            "eikonal": jax.grad(lambda t: eikonal_loss(grad_x(t, points)))(t),
        }
    )(tables)


@functools.cache
def closed_form_derivatives(spec: HashGridSpec) -> dict[str, jax.Array]:
    """`encode_with_jacobian` at `special_points`: features, Jacobian, the field's x-gradient
    `J^T head` and, through them, the eikonal loss's table gradient. Cached like the above,
    and one compile: the first three ride along as the gradient's aux."""
    tables, head, points = random_tables(spec), scalar_head(spec), special_points(spec)

    def eikonal(t):
        features, jacobian = encode_with_jacobian(t, points, spec)
        grad_x = jnp.einsum("pki,k->pi", jacobian, head)
        return eikonal_loss(grad_x), {"features": features, "jacobian": jacobian, "grad_x": grad_x}

    grad, values = jax.jit(jax.grad(eikonal, has_aux=True))(tables)
    return {**values, "eikonal": grad}


@SPECS
def test_gradients_are_finite(spec):
    grads = autodiff_derivatives(spec)
    assert grads["grad_x"].shape == special_points(spec).shape
    for name in ("grad_x", "grad_tables", "eikonal"):
        assert jnp.all(jnp.isfinite(grads[name]))
    # Clamped coordinates of the outside points have zero gradient.
    assert jnp.all(grads["grad_x"][-len(OUTSIDE) :][CLAMPED] == 0)


def interior_points(spec: HashGridSpec, h: float, count: int) -> np.ndarray:
    """Random points at least 2h from every cell face of every level, so x +- h stays inside."""
    points = np.random.default_rng(6).uniform(0, 1, (40 * count, 3))
    keep = np.ones(len(points), bool)
    for n in spec.resolutions:
        frac = points * n - np.floor(points * n)
        keep &= np.all(np.minimum(frac, 1 - frac) > 2 * h * n, axis=1)
    assert keep.sum() >= count
    return points[keep][:count]


@SPECS
def test_x_gradient_matches_finite_differences(spec):
    tables, h = random_tables(spec), 1e-3
    points = jnp.asarray(interior_points(spec, h, 50), jnp.float32)
    jacobian = jax.jit(jax.vmap(jax.jacrev(lambda p: encode(tables, p, spec))))(points)
    for axis in range(3):
        step = jnp.zeros(3).at[axis].set(h)
        # Trilinear is linear along each axis inside a cell: central differences are exact
        # up to float32 rounding (~1e-7 / h).
        fd = (encode(tables, points + step, spec) - encode(tables, points - step, spec)) / (2 * h)
        np.testing.assert_allclose(jacobian[..., axis], fd, rtol=1e-3, atol=2e-3)


def test_x_gradient_on_the_cube_faces_is_the_inside_one():
    spec, h = POW2_SPEC, 1e-3
    tables, head = random_tables(spec), scalar_head(spec)

    def field(x):
        return encode(tables, x, spec) @ head

    # x = 1 is approached from below, z = 0 from above; y = 0.3 is inside a cell.
    points = jnp.array([[1.0, 0.3, 0.0], [1.0 - h, 0.3, 0.0], [1.0, 0.3, h]])
    values = jax.vmap(field)(points)
    grad = jax.grad(field)(points[0])
    np.testing.assert_allclose(grad[0], (values[0] - values[1]) / h, rtol=1e-3, atol=2e-3)
    np.testing.assert_allclose(grad[2], (values[2] - values[0]) / h, rtol=1e-3, atol=2e-3)


def test_resolutions_grow_geometrically():
    spec = HashGridSpec()
    res = spec.resolutions
    assert len(res) == 16 and res[0] == 16 and res[-1] == 2048
    b = math.exp((math.log(2048) - math.log(16)) / 15)
    assert res == tuple(math.floor(16 * b**level + 1e-6) for level in range(16))
    ratios = np.array(res[1:]) / np.array(res[:-1])
    np.testing.assert_allclose(ratios, b, rtol=0.05)
    # b = 2 exactly: float rounding must not floor 2^l * N_min one below.
    assert POW2_SPEC.resolutions == (4, 8, 16, 32)
    assert HashGridSpec(levels=1, min_resolution=8, max_resolution=8).resolutions == (8,)


def test_table_sizes_are_dense_where_the_grid_fits():
    spec = HashGridSpec()
    assert spec.table_sizes == tuple(min(2**19, (n + 1) ** 3) for n in spec.resolutions)
    # N = 58 fits (59^3 <= 2^19), N = 80 does not.
    assert spec.resolutions[4:6] == (58, 80)
    assert spec.table_sizes[:6] == (17**3, 23**3, 31**3, 43**3, 59**3, 2**19)


def test_init_shape_and_range():
    spec = HashGridSpec()
    tables = init_hash_tables(jax.random.PRNGKey(0), spec)
    assert tables.shape == (sum(spec.table_sizes), 2) and tables.dtype == jnp.float32
    # numpy: each jnp reduction would compile once, for a test that runs them once.
    values = np.asarray(tables)
    assert np.max(np.abs(values)) <= 1e-4 and np.std(values) > 5e-5
    assert feature_dim(spec) == 32


def test_invalid_spec_is_refused():
    for bad in (
        dict(min_resolution=64, max_resolution=32),
        dict(levels=1),
        dict(log2_table_size=31),
        dict(features=0),
    ):
        with pytest.raises(ConfigError):
            HashGridSpec(**bad)


def test_jit_and_vmap_match_eager():
    spec = ODD_SPEC
    tables = random_tables(spec)
    points = jnp.asarray(np.random.default_rng(7).uniform(-0.1, 1.1, (4, 5, 3)), jnp.float32)
    with jax.disable_jit():
        eager = encode(tables, points, spec)
    assert eager.shape == (4, 5, feature_dim(spec))
    jitted = jax.jit(encode, static_argnames="spec")(tables, points, spec)
    mapped = jax.vmap(jax.vmap(lambda p: encode(tables, p, spec)))(points)
    per_table = jax.vmap(lambda t: encode(t, points, spec))(jnp.stack([tables, 2 * tables]))
    # Compiled code may fuse `x * N - floor(x * N)` into an FMA, skipping the rounding of the
    # position: the cell fraction moves by up to a float32 ulp of N, the output by 2 max|t| that.
    atol = 2 * max(spec.resolutions) * np.finfo(np.float32).eps
    for compiled in (jitted, mapped, per_table[0], per_table[1] / 2):
        np.testing.assert_allclose(compiled, eager, atol=atol)


# encode_with_jacobian is checked on the irregular spec: 3 features, dense and hashed levels,
# faces at the vertices of every level, the cube's faces and corners (see special_points). Each
# spec costs seconds of compiling, and the index and clamping code it shares with `encode` is
# tested on both specs above.
JACOBIAN_SPEC = ODD_SPEC


def test_encode_with_jacobian_features_are_encode():
    spec = JACOBIAN_SPEC
    got, expected = closed_form_derivatives(spec), autodiff_derivatives(spec)
    np.testing.assert_array_equal(got["features"], expected["features"])


def test_jacobian_matches_jacfwd_of_encode():
    spec = JACOBIAN_SPEC
    tables, points = random_tables(spec), special_points(spec)
    got = closed_form_derivatives(spec)
    assert got["jacobian"].shape == (len(points), feature_dim(spec), 3)
    expected = jax.jit(jax.vmap(jax.jacfwd(lambda p: encode(tables, p, spec))))(points)
    # Entries reach 2 N_max max|t| = 2 N_max. Compiled code may fuse `x * N - floor(x * N)` into
    # an FMA (see test_jit_and_vmap_match_eager), moving a fraction by an ulp of N and an entry
    # by up to ~2 N^2 eps, ~1e-5 N_max here; a wrong weight or scale is off by order N_max.
    atol = 1e-4 * max(spec.resolutions)
    np.testing.assert_allclose(got["jacobian"], expected, rtol=0, atol=atol)
    # The field's x-gradient J^T head, what the eikonal loss is built from, is autodiff's.
    expected_grad_x = autodiff_derivatives(spec)["grad_x"]
    np.testing.assert_allclose(got["grad_x"], expected_grad_x, rtol=0, atol=atol)


def test_jacobian_is_finite_and_zero_along_clamped_axes():
    jacobian = closed_form_derivatives(JACOBIAN_SPEC)["jacobian"]
    assert jnp.all(jnp.isfinite(jacobian))
    outside = jacobian[-len(OUTSIDE) :]
    # Every feature's derivative along a clamped axis is exactly 0; the other axes keep theirs.
    assert jnp.all(jnp.swapaxes(outside, 0, 1)[:, CLAMPED] == 0)
    assert jnp.all(jnp.any(outside != 0, axis=1)[~CLAMPED])


def test_eikonal_table_gradient_matches_second_order_autodiff():
    spec = JACOBIAN_SPEC
    got = closed_form_derivatives(spec)["eikonal"]
    expected = autodiff_derivatives(spec)["eikonal"]
    scale = float(jnp.max(jnp.abs(expected)))
    assert scale > 0
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-5 * scale)


def test_encode_with_jacobian_under_vmap_and_batch_shapes():
    spec = JACOBIAN_SPEC
    tables, expected = random_tables(spec), closed_form_derivatives(spec)
    # vmap over a [4, 25, 3] batch: each call sees leading axes [25], the whole [4, 25].
    points = special_points(spec)[:100].reshape(4, 25, 3)
    features, jacobian = jax.vmap(lambda p: encode_with_jacobian(tables, p, spec))(points)
    assert features.shape == (4, 25, feature_dim(spec))
    assert jacobian.shape == (4, 25, feature_dim(spec), 3)
    np.testing.assert_array_equal(features.reshape(100, -1), expected["features"][:100])
    np.testing.assert_array_equal(jacobian.reshape(100, -1, 3), expected["jacobian"][:100])

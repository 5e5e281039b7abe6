"""Multiresolution hash encoding of Instant-NGP (Müller et al. 2022), in pure JAX.

Terms, fixed once:
- A point `x` lies in the unit cube `[0, 1]^3`, shape `[..., 3]`. Points outside are clamped
  onto the cube, so their encoding is that of the nearest cube point and their x-gradient is 0.
  Kiln's grids live in contracted space `[-2, 2]^3`: callers pass `(z + 2) / 4`.
- There are `L` levels. Level `l` is a grid of `N_l` cells per axis, so `(N_l + 1)^3` vertices;
  vertex `(i, j, k)` sits at `(i, j, k) / N_l`. `N_l = floor(N_min * b^l)` with
  `b = exp((ln N_max - ln N_min) / (L - 1))`: the resolutions grow geometrically from `N_min`
  to `N_max`.
- Every vertex of level `l` owns one row (`F` features) of that level's table, of `T_l` rows.
  Where the whole grid fits, `(N_l + 1)^3 <= 2^log2_table_size`, the table is dense and
  collision free: `T_l = (N_l + 1)^3`, row `i + (N+1) (j + (N+1) k)`. Finer levels hash:
  `T_l = 2^log2_table_size`, row `(i * 1 XOR j * 2654435761 XOR k * 805459861) mod T_l` in
  wrapping uint32 arithmetic, and colliding vertices share a row (the paper's choice: the points
  that matter most dominate a shared row's gradient). Dense coarse levels waste no rows and lose
  nothing to collisions.
- The parameters, `tables`, are one array `[sum(T_l), F]`: every level's table, level 0 first,
  concatenated at fixed row offsets. One array is one pytree leaf: one optimiser state and one
  gradient buffer that every level scatter-adds into, where per-level arrays would give `L` of
  each, and it lets all levels share one `lax.scan` body (a level is then just its resolution,
  row offset and kind, three scalars).
- `encode` trilinearly interpolates the 8 corner rows of the cell around `x`, on every level,
  and returns `[..., L * F]`, level-major: features `l * F ... l * F + F - 1` are level `l`'s.
- `encode_with_jacobian` returns those features and their x-Jacobian `J`, `[..., L * F, 3]`,
  `J[..., k, i] = d features_k / d x_i`. Per level and axis it is `N_l` times the derivative of
  the trilinear interpolation w.r.t. the cell fraction along that axis, computed from the same
  8 gathered corner rows, times the clamp's slope (1 on [0, 1], 0 outside).

The encoding is continuous and piecewise trilinear, so its x-gradient exists almost everywhere
and is finite everywhere: on a cell face the gradient of the cell `floor(x N)` picks is taken
(the cell inside, on the cube's faces). `encode` has no custom gradients, so derivatives of any
order work, the eikonal loss's table gradient of the x-gradient included. That second-order
pass is slow, though; `encode_with_jacobian` gives the same Jacobian without differentiating
w.r.t. `x`, and as both its outputs are linear in the tables, their table gradient is a plain
first-order pass (a scatter-add per corner). Its outputs are ordinary JAX expressions, so they
can also be differentiated w.r.t. `x`: the features as `encode`'s, and the Jacobian as the
piecewise expression it is, inside the cell, whose second derivatives are the mixed partials
of the trilinear (the pure ones are 0); the jumps of the gradient across cell faces are not
represented.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp

from pipeline.errors import ConfigError

# The paper's per-axis primes; 1 for x keeps consecutive x on consecutive rows (cache locality).
HASH_PRIMES = (1, 2654435761, 805459861)
INIT_SCALE = 1e-4
# Row indices are int32: the concatenated tables must stay below 2^31 rows.
MAX_TOTAL_ENTRIES = 2**31 - 1
# A cell's corners as (x, y, z) offsets from its lower vertex, 0 (lower) or 1 (upper).
CORNERS = tuple(itertools.product((0, 1), repeat=3))


@dataclass(frozen=True)
class HashGridSpec:
    """The shape of a hash grid; hashable, so it can be a static argument of `jax.jit`."""

    levels: int = 16
    log2_table_size: int = 19
    features: int = 2
    min_resolution: int = 16
    max_resolution: int = 2048

    def __post_init__(self) -> None:
        if self.levels < 1 or self.features < 1:
            raise ConfigError(
                f"levels and features must be >= 1, got {self.levels}, {self.features}"
            )
        if not 1 <= self.min_resolution <= self.max_resolution:
            raise ConfigError(
                f"need 1 <= min_resolution <= max_resolution, got "
                f"{self.min_resolution}, {self.max_resolution}"
            )
        if self.levels == 1 and self.min_resolution != self.max_resolution:
            raise ConfigError("a single level needs min_resolution == max_resolution")
        if not 1 <= self.log2_table_size <= 30:
            raise ConfigError(f"log2_table_size must be in [1, 30], got {self.log2_table_size}")
        if sum(self.table_sizes) > MAX_TOTAL_ENTRIES:
            raise ConfigError(f"{sum(self.table_sizes)} table rows do not fit int32 indices")

    @property
    def resolutions(self) -> tuple[int, ...]:
        """`N_l` per level: cells per axis, geometric from `min_resolution` to `max_resolution`."""
        if self.levels == 1:
            return (self.min_resolution,)
        log_b = (math.log(self.max_resolution) - math.log(self.min_resolution)) / (self.levels - 1)
        # The tolerance keeps products that are integers in exact arithmetic (N_max itself, or
        # 2^l * N_min when b = 2) from flooring one below after float rounding.
        return tuple(
            math.floor(self.min_resolution * math.exp(level * log_b) + 1e-6)
            for level in range(self.levels)
        )

    @property
    def table_sizes(self) -> tuple[int, ...]:
        """`T_l` per level: `(N_l + 1)^3` rows where that fits (dense), else `2^log2_table_size`."""
        return tuple(min(2**self.log2_table_size, (n + 1) ** 3) for n in self.resolutions)


def feature_dim(spec: HashGridSpec) -> int:
    """Length of the last axis of `encode`'s output, `L * F`."""
    return spec.levels * spec.features


def init_hash_tables(key: jax.Array, spec: HashGridSpec) -> jax.Array:
    """`[sum(spec.table_sizes), F]` float32 tables, uniform in [-1e-4, 1e-4] as in the paper."""
    shape = (sum(spec.table_sizes), spec.features)
    return jax.random.uniform(key, shape, jnp.float32, -INIT_SCALE, INIT_SCALE)


def _clamp_to_unit(x: jax.Array) -> jax.Array:
    """Clamp to [0, 1] with gradient 1 on the closed interval, 0 outside.

    `jnp.clip` splits the gradient in half at x == 0 and x == 1; `where` keeps it whole there.
    """
    return jnp.where(x < 0, 0.0, jnp.where(x > 1, 1.0, x))


def _clamp_slope(x: jax.Array) -> jax.Array:
    """The derivative `_clamp_to_unit` has under autodiff: 1 on [0, 1], 0 outside."""
    return ((x >= 0) & (x <= 1)).astype(x.dtype)


def _level_constants(spec: HashGridSpec) -> dict[str, jax.Array]:
    """Per-level `[L]` arrays that `lax.scan` iterates over: resolution, row offset, hashed."""
    offsets = list(itertools.accumulate(spec.table_sizes[:-1], initial=0))
    hashed = [
        (n + 1) ** 3 > size for n, size in zip(spec.resolutions, spec.table_sizes, strict=True)
    ]
    return {
        "resolution": jnp.asarray(spec.resolutions, jnp.int32),
        "offset": jnp.asarray(offsets, jnp.int32),
        "hashed": jnp.asarray(hashed),
    }


def _cell_along_axis(coord: jax.Array, resolution: jax.Array) -> tuple[jax.Array, jax.Array]:
    """`[...]` coordinates in [0, 1] to (lower vertex index uint32, fraction in [0, 1]).

    The index is capped at `N - 1`, so coord == 1 lands in the last cell with fraction 1
    instead of in a cell that does not exist.
    """
    n = resolution.astype(coord.dtype)
    pos = coord * n
    lower = jnp.clip(jnp.floor(pos), 0, n - 1)
    return lower.astype(jnp.uint32), pos - lower


def _axis_terms(lower: jax.Array, axis: int, resolution: jax.Array) -> tuple:
    """This axis's share of the row index, (hashed, dense), each for the lower and upper corner.

    Both index formulas split into one term per axis: the hash XORs `i * prime`, the dense
    index sums `i * (N+1)^axis`. Two terms per axis give all 8 corners by combining. uint32
    products wrap mod 2^32, which is the hash's arithmetic; dense terms wrap only on hashed
    levels, where they are discarded.
    """
    prime = jnp.uint32(HASH_PRIMES[axis])
    stride = (resolution.astype(jnp.uint32) + 1) ** axis
    upper = lower + 1
    return (lower * prime, upper * prime), (lower * stride, upper * stride)


def _corner_rows(terms: list, corner: tuple, level: dict, mask: jax.Array) -> jax.Array:
    """`[...]` int32 rows of the flat table for one cell corner on one level."""
    hash_x, hash_y, hash_z = (terms[axis][0][corner[axis]] for axis in range(3))
    dense_x, dense_y, dense_z = (terms[axis][1][corner[axis]] for axis in range(3))
    # Hashed tables have 2^T rows, so `mod` is a mask. Both indices are cheap integer work;
    # computing both and selecting keeps one scan body for all levels.
    local = jnp.where(
        level["hashed"], (hash_x ^ hash_y ^ hash_z) & mask, dense_x + dense_y + dense_z
    )
    return local.astype(jnp.int32) + level["offset"]


def _lerp(a: jax.Array, b: jax.Array, t: jax.Array) -> jax.Array:
    """`(1 - t) a + t b`, written so that t = 0 gives a and t = 1 gives b exactly."""
    return (1 - t) * a + t * b


def _gather_corners(
    tables: jax.Array, coords: list, level: dict, mask: jax.Array
) -> tuple[dict, list]:
    """One level's 8 corner rows `{(cx, cy, cz): [..., F]}` and per-axis fractions `[..., 1]`.

    Each corner is its own array, not a slice of a `[..., 8, F]` stack, so that XLA can fuse
    each gather into its consumer instead of materialising the stack.
    """
    terms, fracs = [], []
    for axis, coord in enumerate(coords):
        lower, frac = _cell_along_axis(coord, level["resolution"])
        terms.append(_axis_terms(lower, axis, level["resolution"]))
        fracs.append(frac[..., None])

    def corner_value(corner):
        rows = _corner_rows(terms, corner, level, mask)
        # Rows are in range by construction; "clip" only spares XLA the out-of-bounds fill.
        return jnp.take(tables, rows, axis=0, mode="clip")

    return {corner: corner_value(corner) for corner in CORNERS}, fracs


def _interpolate(corners: dict, fracs: list) -> jax.Array:
    """Trilinear interpolation of the 8 corners, `[..., F]`: lerps along x, then y, then z.

    7 lerps instead of 8 weight products, and a cheaper x-gradient for autodiff.
    """
    along_x = {
        (y, z): _lerp(corners[(0, y, z)], corners[(1, y, z)], fracs[0])
        for y in (0, 1)
        for z in (0, 1)
    }
    along_y = {z: _lerp(along_x[(0, z)], along_x[(1, z)], fracs[1]) for z in (0, 1)}
    return _lerp(along_y[0], along_y[1], fracs[2])


def _encode_level(tables: jax.Array, coords: list, level: dict, mask: jax.Array) -> jax.Array:
    """One level's trilinear interpolation of its 8 corner rows, `[..., F]`."""
    return _interpolate(*_gather_corners(tables, coords, level, mask))


def _fraction_derivative(corners: dict, fracs: list, axis: int) -> jax.Array:
    """d (interpolated value) / d (fraction along `axis`), `[..., F]`, from the 8 corners.

    Corner `c` has weight `prod_b w_b`, `w_b = frac_b` where `c_b = 1` and `1 - frac_b` where
    `c_b = 0`, so `d w_axis / d frac_axis` is +1 or -1: the derivative is the 4 edge
    differences `(b - a)` along `axis`, interpolated across the other two axes. It is written
    as one signed weighted sum of the corners instead of as lerps of differences: the same
    number (weighting before subtracting rounds as autodiff does), but its transpose, the
    table gradient, is then one weight times one cotangent per corner, and XLA's CPU backward
    pass runs about 3x faster than through nested lerps.
    """
    others = [b for b in range(3) if b != axis]
    total = None
    for corner, value in corners.items():
        across = [fracs[b] if corner[b] else 1 - fracs[b] for b in others]
        weight = across[0] * across[1]
        term = weight * value if corner[axis] else -weight * value
        total = term if total is None else total + term
    return total


def _encode_level_with_jacobian(
    tables: jax.Array, coords: list, slopes: list, level: dict, mask: jax.Array
) -> tuple[jax.Array, tuple]:
    """One level's features `[..., F]`, as `_encode_level`, and their 3 x-derivatives `[..., F]`.

    The fraction is `clamp(x) * N - floor(...)`, so `d frac / d x` is `N` times the clamp's
    slope: the chain rule that autodiff applies to `encode`, written out.
    """
    corners, fracs = _gather_corners(tables, coords, level, mask)
    n = level["resolution"].astype(coords[0].dtype)
    columns = tuple(
        _fraction_derivative(corners, fracs, axis) * (n * slopes[axis][..., None])
        for axis in range(3)
    )
    return _interpolate(corners, fracs), columns


def _level_major(per_level: jax.Array, spec: HashGridSpec) -> jax.Array:
    """`[L, ..., F]` scan output to `[..., L * F]`, level-major (see the module docstring)."""
    return jnp.moveaxis(per_level, 0, -2).reshape(*per_level.shape[1:-1], feature_dim(spec))


@functools.partial(jax.jit, static_argnames="spec")
def encode(tables: jax.Array, x: jax.Array, spec: HashGridSpec) -> jax.Array:
    """Hash-grid features of points: `[..., 3]` in [0, 1]^3 (clamped) to `[..., L * F]`.

    `tables` is `[sum(spec.table_sizes), F]` from `init_hash_tables`. `spec` is static; the jit
    caches compiled code per spec and shape for callers outside a jit, and is inlined inside one.
    """
    coords = [_clamp_to_unit(x[..., axis]) for axis in range(3)]
    mask = jnp.uint32(2**spec.log2_table_size - 1)

    def one_level(carry, level):
        return carry, _encode_level(tables, coords, level, mask)

    # A scan compiles the level body once. With the default spec on 2 CPU cores, XLA takes
    # ~20 s to compile the backward pass of a Python loop over the levels, ~2 s for this, and
    # this runs no slower.
    _, per_level = jax.lax.scan(one_level, None, _level_constants(spec))
    return _level_major(per_level, spec)


@functools.partial(jax.jit, static_argnames="spec")
def encode_with_jacobian(
    tables: jax.Array, x: jax.Array, spec: HashGridSpec
) -> tuple[jax.Array, jax.Array]:
    """`encode(tables, x, spec)` `[..., L * F]` and its x-Jacobian `[..., L * F, 3]`.

    `jacobian[..., k, i] = d features_k / d x_i`, in closed form from the same 8 corner rows
    per level that the features interpolate: no extra gathers, no autodiff w.r.t. `x`. It is
    the Jacobian autodiff gives for `encode`, clamping and cell choice included.

    Both outputs are linear in `tables`, so a loss of them (the eikonal loss of `J^T g`)
    differentiates w.r.t. the tables with an ordinary first-order backward pass: one
    scatter-add per corner, instead of the second-order pass through `encode`. Autodiff
    w.r.t. `x` works but gives the Jacobian's in-cell derivatives only (module docstring).
    """
    coords = [_clamp_to_unit(x[..., axis]) for axis in range(3)]
    slopes = [_clamp_slope(x[..., axis]) for axis in range(3)]
    mask = jnp.uint32(2**spec.log2_table_size - 1)

    def one_level(carry, level):
        return carry, _encode_level_with_jacobian(tables, coords, slopes, level, mask)

    _, (per_level, columns) = jax.lax.scan(one_level, None, _level_constants(spec))
    # The 3 columns leave the scan as separate [L, ..., F] arrays and are interleaved once
    # here: stacking them inside the body let XLA fuse the gathers into the stack and redo
    # them per column, which made the forward pass ~2x slower.
    jacobian = jnp.stack([_level_major(column, spec) for column in columns], axis=-1)
    return _level_major(per_level, spec), jacobian

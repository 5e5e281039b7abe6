"""Procedural textures and shading for the sample scene, in JAX at float32.

Terms, as this module uses them:

- A *solid texture* is a function of a world-space point (units, z up), not of a surface
  parameterisation: the colour at a hit point depends on where the point is in the world and on
  its material, never on the camera, the face or the ray that found it. Every view of the scene
  therefore sees the same texture on the same surface, which is what makes the photo set
  consistent ground truth.
- A *material* (`Material`) is the parameter set of the one texture program: a four-colour
  palette that value-noise patches are drawn from, fine speckle, and optionally bricks in the xy
  plane or bands along z. `material_table` packs materials into one float32 array [M, 21], one
  row each with the material's noise-space offset (the scene's seed); samples name their
  material by row index.
- *Radiance* is linear RGB in [0, 1] (before clipping); turning it into image bytes is the
  caller's business. Surface radiance (`surface_colour`) is Lambert + ambient + a mild
  Blinn-Phong highlight under one directional light, scaled by a per-sample `lit` factor in
  {0, 1} that the caller gets from its shadow rays.
- The *sky* (`sky_colour`) is a function of the unit ray direction only, not of the ray's
  origin: a background at infinity (sky gradient, clouds, and far land below the horizon) that
  every camera position agrees on.

All arithmetic is JAX float32 (and uint32 for the lattice hash), so results are deterministic
for a given backend. Inside the texture functions a set of N 3-vectors is component-major,
[3, N] (`dot` works on those); the jitted entry points take and return [N, C] rows.
`run_chunked` feeds any of them fixed-size, zero-padded chunks, so each compiles once.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import trimesh

_AMBIENT = 0.32  # sky fill, so shadowed texture keeps its contrast
_CHUNK = 1 << 17  # samples per jitted shading call (one compiled shape)


@dataclass(frozen=True)
class Material:
    """Parameters of the one texture program; frequencies are in cycles per unit."""

    palette: str  # 4 sRGB hex colours that the noise patches are drawn from
    patch_freq: float
    speckle_freq: float
    tile_freq: float = 0.0  # > 0: bricks in the xy plane (the ground)
    stripe_freq: float = 0.0  # > 0: bands along z (rods, posts)
    specular: float = 0.12
    shininess: float = 40.0

    def linear_palette(self) -> np.ndarray:
        """[4, 3] the palette in linear RGB."""
        rgb = [[int(c[k : k + 2], 16) / 255 for k in (0, 2, 4)] for c in self.palette.split()]
        return np.asarray(rgb) ** 2.2


# A fixed rotation applied between noise octaves, so that the lattices of the octaves never line up.
_OCTAVE_ROTATION = trimesh.transformations.rotation_matrix(0.9, [0.6, -0.5, 0.62])[:3, :3]

# Rows of the transposed material table [21, M] that `material_table` packs.
_PALETTE, _PATCH, _SPECKLE, _TILE, _STRIPE, _SPECULAR, _SHINE = slice(0, 12), 12, 13, 14, 15, 16, 17
_OFFSET = slice(18, 21)


def material_table(materials: Iterable[Material], offsets: np.ndarray) -> np.ndarray:
    """[M, 21] float32: every material's parameters, one row each, with its noise offset.

    `offsets` [M, 3] shifts each material's noise space (one row per material, in order).
    """
    rows = []
    for m, offset in zip(materials, offsets, strict=True):
        scalars = [m.patch_freq, m.speckle_freq, m.tile_freq, m.stripe_freq]
        rows.append([*m.linear_palette().ravel(), *scalars, m.specular, m.shininess, *offset])
    return np.asarray(rows, dtype=np.float32)


def dot(a, b):
    """[N] dot products of [3, N] vectors with [3, N] vectors or one [3] vector."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


_PRIMES = (np.uint32(0x8DA6B343), np.uint32(0xD8163841), np.uint32(0xCB1AB31F))


def _hash(ix, iy, iz):
    """uint32 hash of integer lattice coordinates."""
    return _mix(ix * _PRIMES[0] ^ iy * _PRIMES[1] ^ iz * _PRIMES[2])


def _mix(h):
    """A murmur-style finaliser: every input bit flips about half of the output bits."""
    h = (h ^ (h >> 16)) * np.uint32(0x7FEB352D)
    h = (h ^ (h >> 15)) * np.uint32(0x846CA68B)
    return h ^ (h >> 16)


def _unit(h):
    """uint32 -> float32 in [0, 1)."""
    return (h >> 8).astype(jnp.float32) * jnp.float32(1.0 / (1 << 24))


def _lattice(x):
    """Lattice cell index of x as uint32 (negative cells wrap, which the hash does not mind)."""
    return jax.lax.bitcast_convert_type(jnp.floor(x).astype(jnp.int32), jnp.uint32)


def _value_noise(q):
    """[N] smooth noise in [0, 1) at points q [3, N]: smoothstepped trilinear lattice values."""
    cell = jnp.floor(q)
    w = q - cell
    w = w * w * (3.0 - 2.0 * w)
    # `_hash` of the 8 corners, sharing the per-axis products between them.
    axis = [
        [(_lattice(c) + k) * prime for k in (0, 1)] for c, prime in zip(cell, _PRIMES, strict=True)
    ]
    corner = [
        [[_unit(_mix(axis[0][dx] ^ axis[1][dy] ^ axis[2][dz])) for dz in (0, 1)] for dy in (0, 1)]
        for dx in (0, 1)
    ]
    lerp = lambda a, b, t: a + (b - a) * t  # noqa: E731
    yz = [[lerp(corner[0][y][z], corner[1][y][z], w[0]) for z in (0, 1)] for y in (0, 1)]
    z = [lerp(yz[0][k], yz[1][k], w[1]) for k in (0, 1)]
    return lerp(z[0], z[1], w[2])


def _fbm(q, octaves: int):
    """[N] fractal sum of `octaves` value noises, each twice the frequency, normalised to [0, 1)."""
    total, amplitude, norm = 0.0, 1.0, 0.0
    r = _OCTAVE_ROTATION
    for _ in range(octaves):
        total = total + amplitude * _value_noise(q)
        norm += amplitude
        q = jnp.stack([dot(q, r[k]) * 2.03 + 11.7 for k in range(3)])
        amplitude *= 0.5
    return total / norm


def _pick(palette, index):
    """[3, N] colour number `index` [N] (in 0..3) of each sample's palette [12, N]."""
    colour = [palette[3 * k : 3 * k + 3] for k in range(4)]
    low = jnp.where(index == 0, colour[0], colour[1])
    high = jnp.where(index == 2, colour[2], colour[3])
    return jnp.where(index < 2, low, high)


def _param(table, material, column: int):
    """[N] one material parameter (a column of the table [M, 21]) of each sample."""
    # A 1-D gather per parameter: XLA keeps those cheap inside fused loops; a 2-D one is not.
    return table[:, column][material]


def _params(table, material, columns: slice):
    """[C, N] several material parameters of each sample."""
    return jnp.stack([_param(table, material, k) for k in range(columns.start, columns.stop)])


@jax.jit
def _surface_fields(points, material, table):
    """[7, N] scalar texture fields at points [N, 3]: patch colour index, brightness, speckle,
    brick colour index, brick brightness, grout (0/1), stripe (0/1).

    Kept apart from `_shade` on purpose: XLA would otherwise fuse the noise into each of the
    three colour channels' loops and compute it three times.
    """
    p = points.T
    offset = _params(table, material, _OFFSET)
    q = p * _param(table, material, _PATCH) + offset
    n = _fbm(q, 4)
    # Sharp-edged patches: the fractal noise cut at three levels picks one of four colours.
    patch = (n > 0.44).astype(jnp.float32) + (n > 0.5) + (n > 0.56)
    brightness = 0.6 + 0.8 * _value_noise(q * 3.1 + 5.3)
    speckle = _value_noise(p * _param(table, material, _SPECKLE) + offset * 1.7)
    brick, brick_brightness, grout = _bricks(p, _param(table, material, _TILE))
    stripe_freq = _param(table, material, _STRIPE)
    stripe = (stripe_freq > 0) & (jnp.mod(p[2] * stripe_freq, 1.0) < 0.5)
    return jnp.stack([patch, brightness, speckle, brick, brick_brightness, grout, stripe])


def _bricks(p, freq):
    """Bricks on the xy plane (where freq > 0): colour index, brightness and grout, each [N]."""
    row = jnp.floor(p[1] * freq)
    x = p[0] * freq + 0.5 * row  # every other row shifted by half a brick
    column = jnp.floor(x)
    h = _hash(_lattice(column), _lattice(row), jnp.uint32(7))
    fx, fy = x - column, p[1] * freq - row
    grout = jnp.minimum(jnp.minimum(fx, 1 - fx), jnp.minimum(fy, 1 - fy)) < 0.045
    brightness = 0.3 + 0.8 * _unit(h * np.uint32(2654435761))
    return ((h >> 3) & 3).astype(jnp.float32), brightness, (grout & (freq > 0))


def _albedo(fields, palette, tiled):
    """[3, N] reflectance from the texture fields [7, N] and the palettes [12, N]."""
    patch, brightness, speckle, brick, brick_brightness, grout, stripe = fields
    colour = _pick(palette, patch)
    colour = jnp.where(
        tiled, 0.35 * colour + 0.65 * brick_brightness * _pick(palette, brick), colour
    )
    colour = colour * brightness
    colour = jnp.where(speckle > 0.78, 0.2 * colour, colour)
    colour = jnp.where(speckle < 0.2, 0.4 * colour + 0.55, colour)
    colour = jnp.where(stripe > 0, palette[3:6], colour)
    return jnp.where(grout > 0, 0.04, colour)


@jax.jit
def _shade(fields, normals, view_dirs, lit, material, table, light):
    """[N, 3] radiance of surface samples: Lambert + ambient + Blinn-Phong.

    fields [7, N] from `_surface_fields`; normals and view_dirs [N, 3]; lit [N] in {0, 1}.
    """
    n, d = normals.T, view_dirs.T
    n_dot_l = jnp.clip(dot(n, light), 0.0, 1.0)
    half = light[:, None] - d
    n_dot_h = jnp.clip(dot(n, half) / jnp.sqrt(dot(half, half)), 0.0, 1.0)
    specular, shininess = _param(table, material, _SPECULAR), _param(table, material, _SHINE)
    highlight = specular * n_dot_h**shininess * (n_dot_l > 0)
    tiled = _param(table, material, _TILE) > 0
    albedo = _albedo(fields, _params(table, material, _PALETTE), tiled)
    return (albedo * (_AMBIENT + (1.0 - _AMBIENT) * lit * n_dot_l) + lit * highlight).T


def surface_colour(points, normals, view_dirs, lit, material, table, light):
    """[N, 3] radiance of surface samples; two jitted steps, see `_surface_fields`.

    points [N, 3] world-space hit points; normals [N, 3] unit shading normals facing the ray;
    view_dirs [N, 3] unit ray directions; lit [N] float32 in {0, 1} (1: the light is not
    occluded); material [N] int row indices into `table` (from `material_table`); light [3]
    unit direction towards the light.
    """
    fields = _surface_fields(points, material, table)
    return _shade(fields, normals, view_dirs, lit, material, table, light)


@jax.jit
def _sky_fields(dirs):
    """[4, N] scalar fields of the background along directions [N, 3]: clouds, their shading,
    and the fields and shrubs of the far land below the horizon."""
    d = dirs.T
    clouds = [_fbm(d * 2.5 + 40.0, 5), _value_noise(d * 9.0 + 3.0)]
    return jnp.stack([*clouds, _fbm(d * 7.0 + 20.0, 3), _value_noise(d * 40.0)])


@jax.jit
def _sky_shade(fields, dirs):
    """[N, 3] radiance of the background from its fields [4, N] and directions [N, 3]."""
    cloud, puff, patch, shrub = fields
    up = dirs[:, 2]
    height = jnp.clip(up, 0.0, 1.0) ** 0.6
    horizon, zenith = jnp.array([[0.72], [0.80], [0.90]]), jnp.array([[0.12], [0.28], [0.70]])
    sky = horizon + height * (zenith - horizon)
    cover = jnp.clip((cloud - 0.5) / 0.14, 0.0, 1.0) * jnp.clip(up / 0.15, 0.0, 1.0)
    white = (0.7 + 0.5 * puff) * jnp.array([[0.92], [0.92], [0.95]])
    sky = sky + cover * (white - sky)
    meadow, soil = jnp.array([[0.09], [0.16], [0.04]]), jnp.array([[0.30], [0.20], [0.10]])
    land = jnp.where(patch > 0.5, meadow, soil) * (0.5 + shrub)
    return jnp.where(up < 0, land, sky).T


def sky_colour(dirs):
    """[N, 3] radiance of the background along unit directions [N, 3]: sky, clouds, far land."""
    return _sky_shade(_sky_fields(dirs), dirs)


def run_chunked(fn, samples: list[np.ndarray], *shared) -> np.ndarray:
    """fn over fixed-size chunks of the per-sample arrays (padded), so it compiles once.

    `samples` are arrays with one row per sample, cut into chunks together; `shared` arguments
    go to every call whole. fn returns [chunk, C] rows; the result is their [N, C] concatenation.

    With no samples it still runs one (empty, padded) chunk, so the result has fn's width.
    """
    count = len(samples[0])
    outputs = []
    for start in range(0, max(count, 1), _CHUNK):
        chunk = [a[start : start + _CHUNK] for a in samples]
        if len(chunk[0]) < _CHUNK:
            chunk = [_pad_rows(a, _CHUNK) for a in chunk]
        outputs.append(fn(*chunk, *shared))  # dispatched asynchronously; gathered below
    return np.concatenate([np.asarray(o) for o in outputs])[:count]


def _pad_rows(a: np.ndarray, rows: int) -> np.ndarray:
    """`a` [n, ...] zero-padded to [rows, ...]."""
    out = np.zeros((rows, *a.shape[1:]), a.dtype)
    out[: len(a)] = a
    return out

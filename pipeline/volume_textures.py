"""BOG's real-time appearance (BOG "Appearance", MERF style): a volume texture made of three
planes and a low-resolution voxel grid over contracted space, decoded to diffuse + spherical
Gaussians.

Terms:
- A *point* `z` [N, 3] is in contracted space (pipeline/contraction.py): the mesh's surface point
  x (the barycentric blend of its face's vertices, normalised world coordinates) goes through
  `contract`, so |z| < 2. Per axis the texture coordinate is `s = (z + 2) / 4` in [0, 1].
- A *texel* `t` in [0, 1] is one stored 8-bit value / 255. The *planes* are [3, P, P, C] texels,
  plane k over the axes `PLANE_AXES[k]` (xy, xz, yz) and indexed [k, j, i, c], i along the
  plane's first axis (the texture's s, its width), j along the second (t, its height). The
  *voxels* are [V, V, V, C] texels indexed [k, j, i, c] by the z, y and x texel index, as
  WebGL's 3D textures are (r, t, s).
- Sampling is the GPU's LINEAR filter with CLAMP_TO_EDGE, texel i centred at (i + 0.5) / N:
  per axis `x = s N - 0.5`, taps `i0 = floor(x)` and `i0 + 1`, each clamped to [0, N - 1], weights
  `1 - (x - i0)` and `x - i0`. Bilinear on the planes, trilinear on the voxels. A shader gets the
  same numbers from `texture()` on textures with LINEAR / CLAMP_TO_EDGE samplers (to the GPU's
  sub-texel weight precision).
- A *channel* c is one of C = CHANNELS = 24 numbers per texel, in the fixed order of
  `CHANNEL_NAMES`: diffuse r, g, b, then for each lobe l = 0, 1, 2 its mean x, y, z, colour
  r, g, b and sharpness. Files store them in GROUPS = 6 RGBA textures, channel c in group
  c // 4, component c % 4 (pipeline/gltf_export.py).
- The *feature* of channel c at a point sums the four samples (3 planes, the voxels):
      f = FEATURE_SCALE * (2 t_xy + 2 t_xz + 2 t_yz + 2 t_voxel - 4),
  each sample mapped from [0, 1] to [-1, 1], so a texel of 0.5 is neutral (adds nothing) and
  f lies in [-4 FEATURE_SCALE, 4 FEATURE_SCALE]. The *code* is `u = sigmoid(f)` in (0, 1); the
  codes are exactly pipeline/spherical_gaussians' (`decode`, `shade`), every lobe used.
  FEATURE_SCALE = 3: one texture alone spans codes sigmoid(+-3) = 0.047 .. 0.953, two together
  0.0025 .. 0.9975, and one 8-bit texel step moves f by 6 / 255, about 1.5 code steps of 1/255
  at u = 0.5 (less elsewhere): the four textures together resolve finer than one 8-bit code.
- `texel` arguments are elementwise functions applied to the gathered table entries before
  they are blended: identity for texels, `b / 255` for bytes, sigmoid + 8-bit rounding for the
  fitted logits (pipeline/texture_fitting.py). Since they are elementwise, this equals sampling
  `texel(table)`, but only the taps a batch reads are transformed.

Parameters (`init_params`) are unbounded logits: `planes` [3, P, P, C], `voxels` [V, V, V, C]
and `clear` [3] (the colour of pixels that hit nothing), a texel being
`quantise(sigmoid(logit))` (pipeline/appearance_fitting.quantise).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from pipeline.appearance_fitting import quantise
from pipeline.contraction import contract
from pipeline.spherical_gaussians import NEAR_LOBES
from pipeline.spherical_gaussians import shade as shade_lobes

LOBES = NEAR_LOBES
LOBE_CHANNELS = 7  # mean xyz, colour rgb, sharpness
CHANNELS = 3 + LOBES * LOBE_CHANNELS
GROUPS = CHANNELS // 4
FEATURE_SCALE = 3.0
PLANE_AXES = ((0, 1), (0, 2), (1, 2))
PLANE_NAMES = ("xy", "xz", "yz")
CONTRACTED_EXTENT = 2.0  # textures cover [-2, 2]^3
INIT_LOBE_COLOUR = 0.01  # as appearance_fitting.init_params
INIT_MEAN_LENGTH = 0.5  # |2 u - 1| of the initial mean codes, well inside the code range


def _lobe_names(lobe: int) -> tuple[str, ...]:
    return (
        *(f"sg_mean_{lobe}.{a}" for a in "xyz"),
        *(f"sg_color_{lobe}.{a}" for a in "rgb"),
        f"sg_scale_{lobe}",
    )


CHANNEL_NAMES = ("diffuse.r", "diffuse.g", "diffuse.b") + sum(
    (_lobe_names(lobe) for lobe in range(LOBES)), ()
)


def channel_slices() -> dict:
    """Channel index arrays of each code: diffuse [3], mean [L, 3], colour [L, 3],
    sharpness [L]."""
    first = 3 + LOBE_CHANNELS * np.arange(LOBES)[:, None]
    return {
        "diffuse": np.arange(3),
        "mean": first + np.arange(3),
        "colour": first + 3 + np.arange(3),
        "sharpness": first[:, 0] + 6,
    }


def _identity(values):
    return values


# --- sampling -----------------------------------------------------------------------------


def texture_coordinate(z: jnp.ndarray) -> jnp.ndarray:
    """Contracted coordinates [...] in [-2, 2] to texture coordinates in [0, 1]."""
    return (z + CONTRACTED_EXTENT) / (2.0 * CONTRACTED_EXTENT)


def axis_taps(s, size: int, xp=jnp) -> tuple:
    """GL LINEAR + CLAMP_TO_EDGE along one axis: texture coordinates `s` [...] -> tap indices
    [..., 2] int32 and their weights [..., 2]. `xp` is jax.numpy or numpy."""
    x = s * size - 0.5
    low = xp.floor(x)
    frac = x - low
    low = low.astype(xp.int32)
    index = xp.clip(xp.stack([low, low + 1], axis=-1), 0, size - 1)
    return index, xp.stack([1.0 - frac, frac], axis=-1)


def sample_planes(planes, z: jnp.ndarray, texel: Callable = _identity) -> jnp.ndarray:
    """Bilinear samples [N, 3, C] of each plane [3, P, P, C] at contracted points `z` [N, 3]."""
    size = planes.shape[1]
    index, weight = axis_taps(texture_coordinate(z), size)  # [N, 3, 2] per world axis
    samples = []
    for k, (a, b) in enumerate(PLANE_AXES):
        rows = index[:, b, :, None]  # j: the plane's second axis
        cols = index[:, a, None, :]  # i: its first
        taps = texel(planes[k][rows, cols])  # [N, 2, 2, C]
        w = weight[:, b, :, None] * weight[:, a, None, :]
        samples.append(jnp.einsum("nji,njic->nc", w, taps))
    return jnp.stack(samples, axis=1)


def sample_voxels(voxels, z: jnp.ndarray, texel: Callable = _identity) -> jnp.ndarray:
    """Trilinear samples [N, C] of the voxel grid [V, V, V, C] at contracted points [N, 3]."""
    index, weight = axis_taps(texture_coordinate(z), voxels.shape[0])
    ix, iy, iz = index[:, 0, None, None, :], index[:, 1, None, :, None], index[:, 2, :, None, None]
    taps = texel(voxels[iz, iy, ix])  # [N, 2 (z), 2 (y), 2 (x), C]
    w = weight[:, 2, :, None, None] * weight[:, 1, None, :, None] * weight[:, 0, None, None, :]
    return jnp.einsum("nkji,nkjic->nc", w, taps)


def features(planes, voxels, z: jnp.ndarray, texel: Callable = _identity) -> jnp.ndarray:
    """The summed feature f [N, C] at contracted points `z` [N, 3] (module docstring)."""
    total = jnp.sum(sample_planes(planes, z, texel), axis=1) + sample_voxels(voxels, z, texel)
    return FEATURE_SCALE * (2.0 * total - 4.0)


def codes_from_features(f: jnp.ndarray) -> dict:
    """Features [N, C] -> spherical-Gaussian codes u = sigmoid(f): diffuse [N, 3], mean
    [N, L, 3], colour [N, L, 3], sharpness [N, L] (pipeline/spherical_gaussians.decode's)."""
    u = jax.nn.sigmoid(f)
    return {key: u[:, index] for key, index in channel_slices().items()}


def shade_points(
    planes, voxels, z: jnp.ndarray, dirs: jnp.ndarray, texel: Callable = _identity
) -> jnp.ndarray:
    """RGB [N, 3] in [0, 1] of the surface points `z` [N, 3] seen along unit `dirs` [N, 3]."""
    codes = codes_from_features(features(planes, voxels, z, texel))
    return shade_all_lobes(codes, dirs)


def shade_all_lobes(codes: dict, dirs: jnp.ndarray) -> jnp.ndarray:
    """spherical_gaussians.shade with every lobe (volume textures have no far faces)."""
    return shade_lobes(codes, dirs, jnp.ones(dirs.shape[:-1] + (LOBES,), jnp.float32))


def surface_points(vertices, corners: jnp.ndarray, barycentric: jnp.ndarray) -> jnp.ndarray:
    """Contracted surface points [N, 3]: the barycentric [N, 3] blend of the vertices [V, 3]
    (normalised world coordinates) at each pixel's face corners [N, 3], then `contract`, as a
    fragment shader contracts the interpolated position."""
    x = jnp.einsum("nk,nkc->nc", barycentric, jnp.asarray(vertices)[corners])
    return contract(x, xp=jnp)


def byte_texel(values):
    """uint8 table entries as the GPU reads RGBA8 textures: value / 255."""
    return values.astype(jnp.float32) / 255.0


def logit_texel(values):
    """Fitted logits as the texels they export to: sigmoid, rounded to 8 bits (with the
    straight-through gradient)."""
    return quantise(jax.nn.sigmoid(values))


@jax.jit
def _diffuse_at(planes, voxels, x):
    z = contract(x, xp=jnp)
    return jax.nn.sigmoid(features(planes[..., :3], voxels[..., :3], z, byte_texel))


def vertex_diffuse(planes, voxels, vertices: np.ndarray, chunk: int = 1 << 16) -> np.ndarray:
    """[N, 3] float32 decoded diffuse colour at the vertices [N, 3] (normalised world
    coordinates) of uint8 `planes` and `voxels`: what a generic viewer shows (COLOR_0)."""
    vertices = np.asarray(vertices, np.float32)
    # Chunks padded to one power-of-two size: one compilation per table size and chunk.
    size = min(chunk, 1 << max(len(vertices) - 1, 1).bit_length())
    out = np.zeros((len(vertices), 3), np.float32)
    for start in range(0, len(vertices), size):
        part = vertices[start : start + size]
        padded = np.zeros((size, 3), np.float32)
        padded[: len(part)] = part
        out[start : start + len(part)] = np.asarray(_diffuse_at(planes, voxels, padded))[
            : len(part)
        ]
    return out


# --- initialisation -----------------------------------------------------------------------


def splat_voxels(points: np.ndarray, values: np.ndarray, size: int) -> tuple[np.ndarray, ...]:
    """Trilinear splat of `values` [N, K] at contracted `points` [N, 3] onto a [V, V, V] grid,
    with the sampling's own tap weights: (weighted mean [V, V, V, K], total weight [V, V, V])."""
    index, weight = axis_taps(texture_coordinate(np.asarray(points)), size, xp=np)
    cells = size**3
    total = np.zeros(cells)
    summed = np.zeros((values.shape[1], cells))
    for corner in np.ndindex(2, 2, 2):
        ix, iy, iz = (index[:, axis, corner[axis]] for axis in range(3))
        flat = (iz * size + iy) * size + ix
        w = np.prod([weight[:, axis, corner[axis]] for axis in range(3)], axis=0)
        total += np.bincount(flat, w, cells)
        for k in range(values.shape[1]):
            summed[k] += np.bincount(flat, w * values[:, k], cells)
    mean = (summed / np.maximum(total, 1e-12)).T.reshape(size, size, size, -1)
    return mean.astype(np.float32), total.reshape((size,) * 3).astype(np.float32)


def _logit(u: np.ndarray) -> np.ndarray:
    """float32 logits of `u`, kept 1/512 inside (0, 1) so that they stay finite."""
    u = np.clip(u, 1.0 / 512, 1.0 - 1.0 / 512)
    return np.log(u / (1.0 - u)).astype(np.float32)


def stored_texels(logits: np.ndarray) -> np.ndarray:
    """The texels (byte / 255) that logits export as: round(255 sigmoid(logit)) / 255."""
    return np.round(np.asarray(jax.nn.sigmoid(logits)) * 255.0) / 255.0


def voxel_texels_for(code: np.ndarray, plane_texels: np.ndarray) -> np.ndarray:
    """Voxel texels [..., C] that decode to `code` [..., C] in (0, 1) where all three planes
    hold the texels `plane_texels` [C], clipped to [0, 1]."""
    f = np.log(code / (1.0 - code))
    return np.clip((f / FEATURE_SCALE - 3.0 * (2.0 * plane_texels - 1.0) + 1.0) / 2.0, 0.0, 1.0)


def init_params(
    triplane_resolution: int,
    voxel_resolution: int,
    vertex_points: np.ndarray,
    vertex_diffuse: np.ndarray,
    clear: np.ndarray,
    seed: int = 0,
) -> dict:
    """Initial logits: planes [3, P, P, C], voxels [V, V, V, C], clear [3].

    `vertex_points` [N, 3] are mesh vertices in normalised world coordinates and
    `vertex_diffuse` [N, 3] their colours in [0, 1] (the field's, seen head on); `clear` [3] the
    clear colour. The planes start neutral (texel 0.5) but for the lobe colour, which all four
    textures pull down together to INIT_LOBE_COLOUR as model A starts. The voxels carry the
    rest, solved for the planes' stored 8-bit values: the diffuse splatted from the vertices
    (`splat_voxels`; code 0.5 in voxels no vertex reaches), sharpness code 0.5 (model A's
    choice), and for each lobe one random unit mean (from `seed`) in every voxel: random means
    per voxel, as model A has per vertex, would blend to near-zero vectors between voxels,
    whose directions the normalisation then makes erratic.
    """
    P, V = triplane_resolution, voxel_resolution
    rng = np.random.default_rng(seed)
    slices = channel_slices()
    colour = slices["colour"].ravel()
    plane_t = np.full(CHANNELS, 0.5)
    # Four textures at texel t give f = 4 FEATURE_SCALE (2 t - 1).
    plane_t[colour] = 0.5 + np.log(INIT_LOBE_COLOUR / (1 - INIT_LOBE_COLOUR)) / (8 * FEATURE_SCALE)
    plane_logits = _logit(plane_t)
    code = np.full((V, V, V, CHANNELS), 0.5, np.float32)
    points = contract(np.asarray(vertex_points, np.float64))
    mean, weight = splat_voxels(points, np.asarray(vertex_diffuse, np.float64), V)
    code[..., slices["diffuse"]] = np.where(weight[..., None] > 0, mean, 0.5)
    means = rng.normal(size=(LOBES, 3))
    means /= np.linalg.norm(means, axis=-1, keepdims=True)
    code[..., slices["mean"]] = (1.0 + INIT_MEAN_LENGTH * means) / 2.0
    code[..., colour] = INIT_LOBE_COLOUR
    np.clip(code, 1.0 / 512, 1.0 - 1.0 / 512, out=code)
    return {
        "planes": np.broadcast_to(plane_logits, (3, P, P, CHANNELS)).copy(),
        "voxels": _logit(voxel_texels_for(code, stored_texels(plane_logits))),
        "clear": _logit(np.asarray(clear, np.float64)),
    }

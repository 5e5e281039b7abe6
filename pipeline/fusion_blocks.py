"""Which blocks of a sparse grid the truncation bands of a depth map reach (fusion's allocation).

Terms as in volumetric_fusion.py: a `BlockGrid` in contracted space, block b holding the points
`b * B + [0, B)^3`; a depth map [H, W] of z-depths (finite > 0: a surface); `mu` the truncation
in contracted units. A pixel's band is its ray from mu in front of the surface it saw to mu
behind it, measured in contracted space. A block is *touched* when some band comes within a
pixel's footprint of it: the voxels a view can give a band vote all lie in touched blocks, so
fusion allocates only those (memory grows with the surface, not with R^3).

Each band is taken as the box around its ends (and middle, where the contraction bends it),
grown by the pixel's footprint there and, in contracted space, a quarter voxel for the bend.
Neighbouring pixels give nearly the same box, so boxes are reduced to distinct (first block,
span) codes before they are expanded into block keys.
"""

from __future__ import annotations

import functools

import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera
from pipeline.contraction import contract
from pipeline.errors import InputError
from pipeline.rays import image_uv, pixel_rays

_BEND_VOXELS = 0.25  # allocation margin for the bend of a ray in contracted space


def block_keys(blocks: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """[k] int64 linear id of block indices [k, 3] (row-major over blocks_per_axis^3)."""
    n = grid.blocks_per_axis
    b = np.asarray(blocks, np.int64).reshape(-1, 3)
    return (b[:, 0] * n + b[:, 1]) * n + b[:, 2]


def blocks_of_keys(keys: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """[k, 3] int64 block indices of linear ids [k] (the inverse of `block_keys`)."""
    n = grid.blocks_per_axis
    return np.stack([keys // (n * n), (keys // n) % n, keys % n], axis=-1)


def contraction_scale(points: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """[n] how much `contract` stretches a small step along `directions` [n, 3] (unit) at
    world `points` [n, 3]: |J(x) d|. 1 inside the unit ball; outside, with r = |x| and
    c = cos(x, d), sqrt(((2 - 1/r) / r)^2 (1 - c^2) + (c / r^2)^2)."""
    norm = np.linalg.norm(points, axis=-1)
    r = np.maximum(norm, 1.0)
    cos = np.einsum("ni,ni->n", points, directions) / r
    tangential = (2.0 - 1.0 / r) / r
    scale = np.sqrt(tangential**2 * np.maximum(1.0 - cos**2, 0.0) + (cos / r**2) ** 2)
    return np.where(norm <= 1.0, 1.0, scale)


def surface_points(depth: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """The world points a depth map saw and their unit ray directions, each [3, P] float64
    (component-major; pixels with a finite positive depth only, in raster order)."""
    seen = np.flatnonzero((depth > 0) & (depth < np.inf))  # NaN fails both
    intrinsics = (camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height)
    local = np.take(_camera_frame_rays(*intrinsics), seen, axis=1)
    r = camera.rotation  # by hand: numpy's matmul is slow for 3 x 3 against many points
    dirs = np.stack(
        [r[k, 0] * local[0] + r[k, 1] * local[1] + r[k, 2] * local[2] for k in range(3)]
    )
    return camera.centre[:, None] + dirs * (depth.ravel()[seen] / local[2]), dirs


@functools.lru_cache(maxsize=4)
def _camera_frame_rays(fx: float, fy: float, cx: float, cy: float, width: int, height: int):
    """[3, H * W] unit ray directions of every pixel centre in the camera frame, raster order
    (read-only)."""
    dirs = pixel_rays(np.array([fx, fy, cx, cy]), np.eye(4)[:3], image_uv(width, height))[1]
    dirs = np.ascontiguousarray(dirs.reshape(-1, 3).T)
    dirs.setflags(write=False)
    return dirs


def touched_blocks(
    depth: np.ndarray, camera: Camera, grid: BlockGrid, truncation: float
) -> np.ndarray:
    """[k, 3] int64 the blocks (unique, sorted by key) that the truncation band of a depth map
    reaches: each pixel's ray from mu in front of its surface to mu behind it (mu in contracted
    units), taken as the box around its ends (and middle, where contracted) grown by the pixel's
    footprint there, plus a quarter voxel for the bend of a ray in contracted space."""
    low, high = _pixel_boxes(depth, camera, grid, truncation)
    return blocks_of_keys(_box_keys(low, high, grid), grid)


def coarse_pixels(
    depth: np.ndarray, camera: Camera, grid: BlockGrid, truncation: float
) -> np.ndarray:
    """[H, W] bool: the pixels whose truncation band is too wide for the grid's blocks (it spans
    more than `_MAX_SPAN` - 1 blocks along an axis, which `touched_blocks` refuses). A pixel
    that wide holds no surface detail at this grid's resolution: far surfaces of an unbounded
    scene seen by a low-resolution camera, where the contraction squeezes its footprint's
    world width into many voxels' worth."""
    low, high = _pixel_boxes(depth, camera, grid, truncation)
    b, n = grid.block_cells, grid.blocks_per_axis
    first = np.clip(np.floor(low / b), 0, n - 1)
    last = np.clip(np.floor(high / b), 0, n - 1)
    coarse = np.zeros(depth.shape, bool)
    coarse[np.isfinite(depth) & (depth > 0)] = np.any(last - first >= _MAX_SPAN, axis=0)
    return coarse


def _pixel_boxes(depth, camera: Camera, grid: BlockGrid, truncation: float):
    """(low, high), each [3, P] in grid units: the box of each seen pixel's band, in the raster
    order of the pixels with a finite positive depth."""
    points, dirs = surface_points(depth, camera)
    pixel = 0.75 / min(camera.fx, camera.fy)  # the widest a pixel's frustum is, per unit depth
    # Bands wholly inside the unit ball need no contraction: their ends are mu away in the world.
    in_ball = np.sqrt(np.einsum("ip,ip->p", points, points)) + truncation <= 1.0
    if in_ball.all():  # the common case of a bounded scene: no copies
        return _band_boxes(points, dirs, camera, grid, truncation, pixel, False)
    low, high = np.zeros_like(points), np.zeros_like(points)
    for part, contracted in ((in_ball, False), (~in_ball, True)):
        if part.any():
            p, d = points[:, part], dirs[:, part]
            box = _band_boxes(p, d, camera, grid, truncation, pixel, contracted)
            low[:, part], high[:, part] = box
    return low, high


def _band_boxes(p, d, camera, grid, truncation, pixel, contracted):
    """Boxes (low, high), each [3, P] in grid units, holding the bands around points p [3, P]
    along d [3, P]; `contracted=False` treats space as the unit ball's (straight, no bend)."""
    rel = p - camera.centre[:, None]
    distance = np.sqrt(np.einsum("ip,ip->p", rel, rel))
    if not contracted:
        centre = (p - grid.lo) / grid.voxel
        grow = np.abs(d) * (truncation / grid.voxel)
        grow += 1e-3 + (distance + truncation) * (pixel / grid.voxel)
        return centre - grow, centre + grow
    p, d = p.T, d.T  # [P, 3] for `contract`
    front, back = (_band_length(p, d, sign * truncation) for sign in (-1.0, 1.0))
    # A pixel's frustum is `pixel * depth` wide, and `contract` widens nothing by more than
    # (2 - 1/r) / r <= 2 / r beyond radius r: two bounds on its contracted width.
    near = np.maximum(np.linalg.norm(p, axis=1) - front, 1.0)
    centre = np.linalg.norm(camera.centre)
    width = np.minimum((distance + back) * (2.0 - 1.0 / near) / near, 2.0 * (1.0 + centre / near))
    pad = (_BEND_VOXELS + width * pixel / grid.voxel)[:, None]
    ends = [(contract(p + d * s[:, None]) - grid.lo) / grid.voxel for s in (-front, back)]
    middle = (contract(p) - grid.lo) / grid.voxel
    low = np.minimum(np.minimum(ends[0], ends[1]), middle) - pad
    high = np.maximum(np.maximum(ends[0], ends[1]), middle) + pad
    return low.T, high.T


def _band_length(points: np.ndarray, dirs: np.ndarray, chord: float) -> np.ndarray:
    """[P] the world distance along each ray (forwards for chord > 0, backwards for < 0) whose
    end lies |chord| from the start in contracted space: the local scale's estimate refined by
    two secant steps (exact inside the unit ball)."""
    start = contract(points)
    length = abs(chord) / contraction_scale(points, dirs)
    for _ in range(2):
        end = contract(points + np.sign(chord) * length[:, None] * dirs)
        length = length * abs(chord) / np.maximum(np.linalg.norm(end - start, axis=-1), 1e-12)
    return length


_MAX_SPAN = 4  # blocks a box may span along an axis


def _box_keys(low: np.ndarray, high: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """Sorted unique keys of the blocks that boxes [low, high] ([3, P] grid units) overlap,
    the boxes clipped to the grid (those wholly outside it dropped). Boxes are first reduced to
    distinct (first block, span) codes, as neighbouring pixels give nearly the same box."""
    n, b = grid.blocks_per_axis, grid.block_cells
    low = np.floor(low / b).astype(np.int64)
    high = np.floor(high / b).astype(np.int64)
    if low.size and (low.min() < 0 or high.max() >= n):
        inside = ~((high < 0) | (low >= n)).any(axis=0)
        low, high = np.clip(low[:, inside], 0, n - 1), np.clip(high[:, inside], 0, n - 1)
    span = high - low
    if span.size and span.max() >= _MAX_SPAN:
        raise InputError(
            f"the depth map is too coarse for this grid: a pixel's truncation band spans more "
            f"than {_MAX_SPAN} blocks of {b} voxels; render depth maps with more pixels, or use "
            f"larger blocks or a coarser grid"
        )
    if span.size == 0:  # a view that saw no surface (or none on the grid) bands nothing
        return np.zeros(0, np.int64)
    m = _MAX_SPAN
    first = (low[0] * n + low[1]) * n + low[2]  # block_keys of the first blocks
    codes = ((first * m + span[0]) * m + span[1]) * m + span[2]
    codes = unique_keys(codes[np.r_[True, codes[1:] != codes[:-1]]])  # raster neighbours repeat
    first, code = np.divmod(codes, m**3)
    keys = []
    for value in np.flatnonzero(np.bincount(code, minlength=m**3)):  # at most m^3 spans
        sx, sy, sz = value // (m * m), (value // m) % m, value % m
        offsets = (np.arange(sx + 1)[:, None, None] * n + np.arange(sy + 1)[:, None]) * n
        offsets = (offsets + np.arange(sz + 1)).ravel()
        keys.append((first[code == value][:, None] + offsets).ravel())
    return unique_keys(np.concatenate(keys) if keys else np.zeros(0, np.int64))


def unique_keys(keys: np.ndarray) -> np.ndarray:
    """Sorted unique int64 keys; a bitmap over their range when it is small (faster than a sort)."""
    if len(keys) == 0:
        return keys
    low, high = int(keys.min()), int(keys.max())
    if high - low > 16 * len(keys):
        keys = np.sort(keys)  # numpy 2's np.unique hashes first: several times slower
        return keys[np.r_[True, keys[1:] != keys[:-1]]]
    marks = np.zeros(high - low + 1, bool)
    marks[keys - low] = True
    return np.flatnonzero(marks) + low

"""Volumetric fusion of depth maps (Curless and Levoy 1996), block-sparse, in contracted space.

BOG's fusion stage (methods.md, "BOG 4"): every view's depth map votes for a truncated signed
distance on the grid, the votes are averaged, free space that enough views see through is carved,
and marching cubes extracts the surface.

Terms:
- `grid` is a `BlockGrid` (block_grid.py) in contracted space: point (i, j, k) at
  `lo + (i, j, k) * voxel`. Storage is block-sparse: block b holds the B^3 points
  `b * B + [0, B)^3` (B = `grid.block_cells`), and only blocks that some depth map's truncation
  band reaches are allocated; the dense R^3 array is never made.
- A depth map is [H, W] float: the metric depth along the camera's +z axis (not the distance
  along the ray), in world units. `> 0` and finite: a surface was seen; `+inf`: the ray hit
  nothing (free space all along it); `0` or NaN: unknown (no vote).
- The signed distance of a voxel for one view, `sdf`, is measured along the voxel's ray from
  the voxel to the surface seen at the pixel it projects into (nearest pixel), positive in
  front of the surface: `(depth - z) * |p| / z` world units (p: the voxel in camera
  coordinates). For blocks wholly inside the unit ball that is also its contracted length (the
  contraction is the identity there); elsewhere it is the length of the chord from the voxel to
  that surface point in contracted space. So the truncation `mu = truncation_voxels * voxel` is
  a fixed number of grid voxels everywhere: outside the unit ball it spans about `mu / s` world
  units, s the contraction's local scale along the ray (`contraction_scale`), growing with
  distance as the contraction squeezes space.
- A view casts a *band* vote on a voxel with `-mu <= sdf <= mu`: `sdf / mu` enters the weighted
  running average `tsdf` (Curless and Levoy), weighted 1 (`constant`) or falling linearly to 0
  at `-mu` behind the surface (`linear`, which keeps the back faces of thin structures from
  eating the front ones). A *free* vote is `sdf > mu` or a pixel that saw nothing. Occluded
  voxels (`sdf < -mu`) and unknown pixels get no vote. A voxel without band votes has weight 0:
  unobserved, and marching cubes makes no triangle touching it.
- Space carving, kept apart from the average as Curless and Levoy do: a voxel the band votes
  put inside (tsdf < 0) is *carved* (read as +1, outside) when `free >= carve_min_views` and
  `free >= carve_fraction * (band + free)`. A floater that one view saw but others see through
  is gone; a surface that many views agree on stays. Free votes are only counted for such
  voxels, the only ones carving can change.

Fusion is three passes over the views: (1) each view's bands allocate the blocks they reach
(`fusion_blocks.touched_blocks`); (2) each view casts its band votes on the blocks its bands
reached, which hold every voxel it can give one; (3) each view casts its free votes on the
voxels the band votes put inside, wherever they are, so a block allocated for a late view still
gets the free votes of earlier ones. Blocks wholly inside the
unit ball are projected with one affine map per block; others map every voxel through
`uncontract`. Arrays go through numpy in chunks that fit the cache, on a few threads (numpy
releases the GIL): the first pass's views, and each view's chunks in the other two.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Literal

import numpy as np

from pipeline.block_grid import BlockGrid
from pipeline.block_marching_cubes import march_block, weld_blocks
from pipeline.cameras import Camera
from pipeline.contraction import contract, uncontract
from pipeline.errors import ConfigError, InputError
from pipeline.fusion_blocks import block_keys, blocks_of_keys, touched_blocks, unique_keys

Progress = Callable[[int, int], None]

_NEAR = 1e-6  # world units: voxels closer to the camera plane than this get no vote


@dataclass(frozen=True)
class FusionParams:
    """How depth maps are fused; see the module docstring for each term."""

    truncation_voxels: float = 3.0
    weighting: Literal["constant", "linear"] = "linear"
    carve_fraction: float = 0.5
    carve_min_views: int = 2
    chunk_blocks: int = 256  # blocks per numpy pass: 256 * 8^3 float32 is 512 KiB
    threads: int | None = None  # default: the machine's CPU count
    extract_blocks: int = 4  # blocks per axis given to one marching-cubes call

    def __post_init__(self) -> None:
        if not self.truncation_voxels > 0:
            raise ConfigError(f"truncation_voxels must be > 0, got {self.truncation_voxels}")
        if self.weighting not in ("constant", "linear"):
            raise ConfigError(f"weighting must be 'constant' or 'linear', got {self.weighting!r}")
        if not 0 < self.carve_fraction <= 1:
            raise ConfigError(f"carve_fraction must be in (0, 1], got {self.carve_fraction}")
        if self.carve_min_views < 1:
            raise ConfigError(f"carve_min_views must be >= 1, got {self.carve_min_views}")
        if self.chunk_blocks < 1 or self.extract_blocks < 1:
            raise ConfigError("chunk_blocks and extract_blocks must be >= 1")


@dataclass(frozen=True)
class SparseTSDF:
    """The fused grid: N allocated blocks, sorted by `block_keys`.

    blocks [N, 3] int64 block indices; weighted_sum and weight [N, B, B, B] float32, the sums
    of w * sdf / mu and of w over the band votes (weight 0: unobserved); band_votes and
    free_votes [N, B, B, B] uint16 vote counts (free votes only where tsdf < 0). truncation is
    mu in contracted units.
    """

    grid: BlockGrid
    truncation: float
    blocks: np.ndarray
    weighted_sum: np.ndarray
    weight: np.ndarray
    band_votes: np.ndarray
    free_votes: np.ndarray

    @property
    def tsdf(self) -> np.ndarray:
        """[N, B, B, B] float32 the weighted mean band vote in [-1, 1]; 1 where unobserved."""
        out = np.ones_like(self.weighted_sum)
        return np.divide(self.weighted_sum, self.weight, out=out, where=self.weight > 0)

    @property
    def block_keys(self) -> np.ndarray:
        """[N] int64 linear block ids, ascending."""
        return block_keys(self.blocks, self.grid)

    def slots(self, blocks: np.ndarray) -> np.ndarray:
        """[k] index of each of `blocks` [k, 3] in this grid's arrays, -1 if not allocated."""
        return _slots_of_keys(self.block_keys, block_keys(blocks, self.grid))


def empty_volume(blocks: np.ndarray, grid: BlockGrid, truncation: float) -> SparseTSDF:
    """A grid with `blocks` [N, 3] allocated (sorted by key here) and no votes."""
    blocks = np.asarray(blocks, np.int64).reshape(-1, 3)
    blocks = blocks[np.argsort(block_keys(blocks, grid))]
    shape = (len(blocks),) + (grid.block_cells,) * 3
    sums = [np.zeros(shape, np.float32) for _ in range(2)]
    counts = [np.zeros(shape, np.uint16) for _ in range(2)]
    return SparseTSDF(grid, float(truncation), blocks, *sums, *counts)


def _slots_of_keys(sorted_keys: np.ndarray, query: np.ndarray) -> np.ndarray:
    if len(sorted_keys) == 0:
        return np.full(len(query), -1)
    pos = np.minimum(np.searchsorted(sorted_keys, query), len(sorted_keys) - 1)
    return np.where(sorted_keys[pos] == query, pos, -1)


# -- signed distances -----------------------------------------------------------------------


@dataclass(frozen=True)
class _View:
    """One depth map ready for lookups: `padded` [(H + 2) * (W + 2)] float32 with a one-pixel
    border of -inf (outside the image), -inf for unknown pixels and +inf where nothing was hit."""

    camera: Camera
    padded: np.ndarray


def _prepare_view(depth: np.ndarray, camera: Camera) -> _View:
    depth = np.asarray(depth, np.float32)
    known = np.where(depth > 0, depth, -np.inf)  # NaN > 0 is False: unknown
    return _View(camera, np.pad(known, 1, constant_values=-np.inf).ravel())


def _signed_distance(view: _View, x, y, z, positions, truncation: float) -> np.ndarray:
    """sdf / mu (module docstring) of voxels at camera coordinates x, y, z (float32, same
    shape; overwritten). +inf: free all along; -inf: outside the image, behind the camera or
    unknown. `positions` (contracted, world) [..., 3] switches to the contracted chord."""
    cam = view.camera
    behind = (z <= _NEAR) if z.min() <= _NEAR else None
    if behind is not None:
        z[behind] = _NEAR
    inv_z = np.divide(1.0, z, dtype=np.float32)
    x *= inv_z  # x, y become normalised image coordinates
    y *= inv_z
    pixel = _pixel_index(y, cam.fy, cam.cy, cam.height)
    pixel *= cam.width + 2
    pixel += _pixel_index(x, cam.fx, cam.cx, cam.width)
    if behind is not None:
        pixel[behind] = 0  # the border: no vote
    t = np.take(view.padded, pixel)  # twice as fast as view.padded[pixel]
    if positions is not None:
        t = _contracted_distance(positions, cam, t)
    else:
        # |p| / z = sqrt(1 + x^2 + y^2) turns the z difference into the distance along the ray.
        ray = np.multiply(x, x, out=x)  # x and y are ours to overwrite
        ray += np.multiply(y, y, out=y)
        ray += 1
        np.sqrt(ray, out=ray)
        t -= z
        t *= ray
    t *= np.float32(1.0 / truncation)
    return t


def _pixel_index(normalised: np.ndarray, focal: float, centre: float, size: int) -> np.ndarray:
    """int32 column (or row) in the padded image: 0 and size + 1 are the border."""
    out = normalised * np.float32(focal)
    out += np.float32(centre + 1)
    np.clip(out, 0, size + 1, out=out)
    return out.astype(np.int32)


def _contracted_distance(positions, camera: Camera, depth: np.ndarray) -> np.ndarray:
    """float32 the signed distance from each voxel to the surface its pixel saw, in contracted
    units: the chord between the two in contracted space, positive in front. positions:
    contracted and world positions [..., 3]; depth: the pixel's z-depth [...] (+-inf kept).
    In float64, from the depth rather than a difference, so far voxels keep their precision."""
    contracted, world = positions
    rays = world - camera.centre
    distance = np.linalg.norm(rays, axis=-1)
    rays /= np.maximum(distance, 1e-300)[..., None]
    finite = np.isfinite(depth)
    cos = rays @ camera.forward
    surface_distance = np.where(finite, depth, 0.0) / np.maximum(cos, 1e-300)
    surface = camera.centre + rays * surface_distance[..., None]
    chord = np.linalg.norm(contract(surface) - contracted, axis=-1)
    signed = np.copysign(chord, surface_distance - distance)
    return np.where(finite, signed, depth).astype(np.float32)


# -- band votes -----------------------------------------------------------------------------


def _blocks_in_ball(blocks: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """[N] bool: every point of the block lies in the unit ball (contraction is the identity)."""
    origin = grid.lo + blocks * grid.block_cells * grid.voxel
    end = origin + (grid.block_cells - 1) * grid.voxel
    return np.linalg.norm(np.maximum(np.abs(origin), np.abs(end)), axis=1) <= 1.0


@functools.lru_cache(maxsize=4)
def _block_offsets(block_cells: int, voxel: float) -> np.ndarray:
    """[B^3, 3] contracted offsets of a block's points from its first point (read-only)."""
    local = np.stack(np.meshgrid(*[np.arange(block_cells)] * 3, indexing="ij"), -1)
    offsets = local.reshape(-1, 3) * voxel
    offsets.setflags(write=False)
    return offsets


def _block_points(volume: SparseTSDF, steps, camera: Camera, slots: np.ndarray):
    """Camera coordinates (x, y, z), each [k, B^3] float32, of the points of blocks `slots`,
    and their (contracted, world) positions [k, B^3, 3]. Blocks in the ball pass `steps`
    (`_block_steps`) and get None for positions; the others pass None."""
    grid = volume.grid
    origin = grid.lo + volume.blocks[slots] * grid.block_cells * grid.voxel
    offsets = _block_offsets(grid.block_cells, grid.voxel)
    rotation, translation = camera.w2c[:, :3], camera.w2c[:, 3]
    if steps is not None:  # in the ball contraction is the identity: one affine map a block
        base = _transform(rotation, translation, origin.T)
        return *(base[k].astype(np.float32)[:, None] + steps[k] for k in range(3)), None
    contracted = origin[:, None, :] + offsets[None]
    world = uncontract(contracted)
    cam = _transform(rotation, translation, np.moveaxis(world, -1, 0))
    return *(c.astype(np.float32) for c in cam), (contracted, world)


def _block_steps(camera: Camera, grid: BlockGrid) -> np.ndarray:
    """[3, B^3] float32 a block's points from its first point, in camera axes."""
    offsets = _block_offsets(grid.block_cells, grid.voxel).T
    return np.stack(_transform(camera.w2c[:, :3], np.zeros(3), offsets)).astype(np.float32)


def _vote_band(volume: SparseTSDF, view: _View, slots, steps, params) -> None:
    """Add one view's band votes to the points of blocks `slots` (in place); `steps` as for
    `_block_points`."""
    x, y, z, positions = _block_points(volume, steps, view.camera, slots)
    t = _signed_distance(view, x, y, z, positions, volume.truncation)
    band = np.abs(t) <= 1  # most points of a block get no band vote
    voted = np.flatnonzero(band)
    t = t.reshape(-1)[voted]
    w = np.minimum(t + 1, 1) if params.weighting == "linear" else np.ones_like(t)
    # Row r of the chunk is block slots[r]: shift each row's votes there (no division).
    shift = (slots - np.arange(len(slots))) * z.shape[1]
    index = voted + np.repeat(shift, np.count_nonzero(band, axis=1))  # distinct: one vote each
    for store, vote in ((volume.weighted_sum, t * w), (volume.weight, w), (volume.band_votes, 1)):
        store.reshape(-1)[index] += vote


def integrate_view(
    volume: SparseTSDF, depth: np.ndarray, camera: Camera, params: FusionParams = FusionParams()
) -> None:
    """Add one depth map's band votes to the allocated blocks its band reaches (in place)."""
    touched = block_keys(touched_blocks(depth, camera, volume.grid, volume.truncation), volume.grid)
    slots = _slots_of_keys(volume.block_keys, touched)
    in_ball = _blocks_in_ball(volume.blocks, volume.grid)
    view = _prepare_view(depth, camera)
    with _workers(params) as pool:
        _integrate_band(volume, view, slots[slots >= 0], in_ball, params, pool)


def _integrate_band(volume, view: _View, slots, in_ball: np.ndarray, params, pool) -> None:
    chunks = [
        (part, flag)
        for flag in (True, False)
        for part in _chunks(slots[in_ball[slots] == flag], params.chunk_blocks, params)
    ]
    steps = _block_steps(view.camera, volume.grid)

    def vote(chunk) -> None:
        part, ball = chunk
        _vote_band(volume, view, part, steps if ball else None, params)

    _run(vote, chunks, pool)


def _chunks(items: np.ndarray, size: int, params: FusionParams) -> list[np.ndarray]:
    """items cut into runs of at most `size`, of equal lengths and as many as a multiple of the
    threads, so that no thread is left working alone at the end of a view."""
    if len(items) == 0:
        return []
    threads = _thread_count(params)
    count = -(-len(items) // size)
    return np.array_split(items, min(-(-count // threads) * threads, len(items)))


def _run(fn: Callable, chunks: list, pool: ThreadPoolExecutor | None) -> None:
    """fn over chunks on the pool's threads (`_workers`); the chunks must write disjoint
    memory."""
    if pool is None or len(chunks) < 2:
        for chunk in chunks:
            fn(chunk)
        return
    list(pool.map(fn, chunks))


@contextmanager
def _workers(params: FusionParams) -> Iterator[ThreadPoolExecutor | None]:
    """A thread pool (None for one thread) for a whole pass over the views: threads started
    for each view would cost about a millisecond a view."""
    threads = _thread_count(params)
    if threads == 1:
        yield None
        return
    with ThreadPoolExecutor(threads) as pool:
        yield pool


def _thread_count(params: FusionParams) -> int:
    return max(1, params.threads or os.cpu_count() or 1)


# -- free votes -----------------------------------------------------------------------------


def count_free_votes(
    volume: SparseTSDF,
    depths: Sequence[np.ndarray] | np.ndarray,
    cameras: Sequence[Camera],
    params: FusionParams = FusionParams(),
    after_view: Callable[[], None] | None = None,
) -> None:
    """Add the free votes of every view to the voxels its band votes say are inside
    (tsdf < 0), in place. Run it once all band votes are in."""
    chunks = _candidate_chunks(volume, params)
    with _workers(params) as pool:
        for depth, camera in zip(depths, cameras, strict=True):
            _count_view_free_votes(volume, _prepare_view(depth, camera), chunks, pool)
            if after_view is not None:
                after_view()


def _count_view_free_votes(volume: SparseTSDF, view: _View, chunks, pool) -> None:
    free = volume.free_votes.reshape(-1)
    rotation = view.camera.w2c[:, :3].astype(np.float32)
    translation = view.camera.w2c[:, 3].astype(np.float32)

    def vote(chunk) -> None:
        target, world, positions = chunk
        x, y, z = _transform(rotation, translation, world)
        t = _signed_distance(view, x, y, z, positions, volume.truncation)
        free[target[t > 1]] += 1

    _run(vote, chunks, pool)


def _transform(rotation: np.ndarray, translation: np.ndarray, points) -> list[np.ndarray]:
    """rotation @ p + translation for points given as 3 coordinate arrays (numpy's matmul is
    slow for a 3 x 3 matrix against many points)."""
    x, y, z = points
    return [
        x * rotation[k, 0] + y * rotation[k, 1] + z * rotation[k, 2] + translation[k]
        for k in range(3)
    ]


def _candidate_chunks(volume: SparseTSDF, params: FusionParams) -> list[tuple]:
    """The voxels free votes are counted for, in chunks: (flat indices [m], world positions
    [3, m] float32, (contracted, world) [m, 3] float64 or None for blocks in the ball)."""
    grid, per_block = volume.grid, volume.weight[0].size
    candidates = np.flatnonzero(volume.weighted_sum.reshape(-1) < 0)
    slots, local = np.divmod(candidates, per_block)
    first_points = grid.lo + volume.blocks[slots] * grid.block_cells * grid.voxel
    contracted = first_points + _block_offsets(grid.block_cells, grid.voxel)[local]
    world = uncontract(contracted)
    in_ball = _blocks_in_ball(volume.blocks, grid)[slots]
    chunks = []
    for flag in (True, False):
        for part in _chunks(
            np.flatnonzero(in_ball == flag), params.chunk_blocks * per_block, params
        ):
            positions = None if flag else (contracted[part], world[part])
            chunks.append((candidates[part], world[part].T.astype(np.float32), positions))
    return chunks


# -- the whole fusion -------------------------------------------------------------------------


def fuse_depth_maps(
    depths: Sequence[np.ndarray] | np.ndarray,
    cameras: Sequence[Camera],
    grid: BlockGrid,
    params: FusionParams = FusionParams(),
    progress: Progress | None = None,
) -> SparseTSDF:
    """Fuse depth maps (one [H, W] per camera, z-depth in world units) into a sparse TSDF.

    `progress(done, total)` is called after each view of each of the three passes
    (total = 3 * views).
    """
    total = 3 * len(cameras)
    blocks, touched = touched_by_views(
        depths, cameras, grid, params, None if progress is None else progress
    )
    return fuse_blocks(
        depths,
        cameras,
        grid,
        blocks,
        touched,
        params,
        None if progress is None else lambda d, _: progress(len(cameras) + d, total),
    )


def touched_by_views(
    depths: Sequence[np.ndarray] | np.ndarray,
    cameras: Sequence[Camera],
    grid: BlockGrid,
    params: FusionParams = FusionParams(),
    progress: Progress | None = None,
) -> tuple[np.ndarray, list[np.ndarray]]:
    """Fusion's first pass: the blocks [N, 3] some view's truncation band reaches (sorted by
    key), and each view's block keys [k_v] (`fusion_blocks.block_keys`).

    `progress(done, total)` after each view, total = 3 * views (the whole fusion's count)."""
    _check_inputs(depths, cameras)
    truncation = params.truncation_voxels * grid.voxel

    def view_keys(view) -> np.ndarray:
        depth, camera = view
        return block_keys(touched_blocks(np.asarray(depth), camera, grid, truncation), grid)

    touched = []
    views = zip(depths, cameras, strict=True)
    with _workers(params) as pool:  # views are independent here
        per_view = map(view_keys, views) if pool is None else pool.map(view_keys, views)
        for done, keys in enumerate(per_view, start=1):
            touched.append(keys)
            if progress is not None:
                progress(done, 3 * len(cameras))
    keys = unique_keys(np.concatenate(touched)) if touched else np.zeros(0, np.int64)
    return blocks_of_keys(keys, grid), touched


def fuse_blocks(
    depths: Sequence[np.ndarray] | np.ndarray,
    cameras: Sequence[Camera],
    grid: BlockGrid,
    blocks: np.ndarray,
    touched: Sequence[np.ndarray],
    params: FusionParams = FusionParams(),
    progress: Progress | None = None,
) -> SparseTSDF:
    """Fusion's second and third passes on `blocks` [N, 3] only (any subset of the first pass's
    blocks; `touched` its per-view keys): every view's band votes, then its free votes. Each
    voxel's votes depend on its own position only, so fusing disjoint subsets and merging them
    (`merge_volumes`) gives exactly the whole fusion: that is how it is sharded.

    `progress(done, total)` after each view of each pass, total = 2 * views."""
    _check_inputs(depths, cameras)
    volume = empty_volume(blocks, grid, params.truncation_voxels * grid.voxel)
    in_ball, keys = _blocks_in_ball(volume.blocks, grid), volume.block_keys
    total = 2 * len(cameras)
    views = zip(depths, cameras, touched, strict=True)
    with _workers(params) as pool:
        for done, (depth, camera, view_keys) in enumerate(views, start=1):
            slots = _slots_of_keys(keys, np.asarray(view_keys))
            view = _prepare_view(depth, camera)
            _integrate_band(volume, view, slots[slots >= 0], in_ball, params, pool)
            if progress is not None:
                progress(done, total)
    counted = iter(range(len(cameras) + 1, total + 1))
    count_free_votes(
        volume,
        depths,
        cameras,
        params,
        after_view=None if progress is None else lambda: progress(next(counted), total),
    )
    return volume


def merge_volumes(parts: Sequence[SparseTSDF]) -> SparseTSDF:
    """One volume of the blocks of `parts` (disjoint block sets of the same grid), sorted."""
    if not parts:
        raise InputError("no fused volumes to merge")
    grid, truncation = parts[0].grid, parts[0].truncation
    blocks = np.concatenate([p.blocks for p in parts])
    order = np.argsort(block_keys(blocks, grid), kind="stable")
    arrays = [
        np.concatenate([getattr(p, name) for p in parts])[order]
        for name in ("weighted_sum", "weight", "band_votes", "free_votes")
    ]
    merged = SparseTSDF(grid, truncation, blocks[order], *arrays)
    if len(np.unique(merged.block_keys)) != len(blocks):
        raise InputError("the fused volumes to merge share blocks")
    return merged


def _check_inputs(depths, cameras: Sequence[Camera]) -> None:
    if len(cameras) == 0:
        raise InputError("volumetric fusion needs at least one depth map and camera")
    if len(depths) != len(cameras):
        raise InputError(f"{len(depths)} depth maps for {len(cameras)} cameras: give one each")
    if len(cameras) > np.iinfo(np.uint16).max:
        raise InputError(f"at most 65535 views can be fused, got {len(cameras)}")
    for k, (depth, camera) in enumerate(zip(depths, cameras, strict=True)):
        depth = np.asarray(depth)
        if depth.shape != (camera.height, camera.width):
            raise InputError(
                f"depth map {k} is {depth.shape}, its camera is {camera.height} x {camera.width}"
            )
        if np.any(depth < 0):
            raise InputError(f"depth map {k} has negative depths: use 0 or NaN for unknown")


# -- extraction -------------------------------------------------------------------------------


def carved(volume: SparseTSDF, params: FusionParams = FusionParams()) -> np.ndarray:
    """[N, B, B, B] bool: voxels the band votes put inside that enough views see through."""
    free = volume.free_votes.astype(np.float32)
    votes = free + volume.band_votes
    inside = volume.weighted_sum < 0
    return inside & (free >= params.carve_min_views) & (free >= params.carve_fraction * votes)


def extract_mesh(
    volume: SparseTSDF, params: FusionParams = FusionParams(), world: bool = True
) -> tuple[np.ndarray, np.ndarray]:
    """The fused surface: marching cubes at 0 over the allocated blocks, welded.

    Cells touching an unobserved voxel (weight 0) make no triangles, so the back of a
    truncation band that no view saw past makes no false surface; carved voxels read as +1.
    Blocks go to marching cubes in groups of `params.extract_blocks`^3, each with the first
    layer of points of the next groups, so groups share their boundary points.
    Returns vertices [n, 3] float64 (world coordinates, or contracted with world=False) and
    faces [m, 3] int32, normals towards free space.
    """
    grid, c = volume.grid, params.extract_blocks
    points = c * grid.block_cells + 1
    values, valid = _point_values(volume, params)
    offsets = np.stack(np.meshgrid(*[np.arange(c + 1)] * 3, indexing="ij"), -1).reshape(-1, 3)
    keys, meshes = volume.block_keys, []
    for group in np.unique(volume.blocks // c, axis=0):
        origin = group * c * grid.block_cells
        members = group * c + offsets
        slots = _slots_of_keys(keys, block_keys(members, grid))
        slots[(slots < 0) | np.any(members >= grid.blocks_per_axis, axis=1)] = len(keys)
        crop = (slice(points),) * 3
        group_values = _tile_blocks(values[slots], c + 1)[crop]
        group_valid = _clip_to_grid(_tile_blocks(valid[slots], c + 1)[crop], origin, grid)
        inside = group_values[group_valid]
        if len(inside) and inside.min() < 0 < inside.max():
            meshes.append(
                march_block(group_values, tuple(int(o) for o in origin), 0.0, group_valid)
            )
    vertices, faces = weld_blocks(meshes)
    contracted = grid.lo + vertices.astype(np.float64) * grid.voxel
    return (uncontract(contracted) if world else contracted), faces


def _point_values(volume: SparseTSDF, params: FusionParams) -> tuple[np.ndarray, np.ndarray]:
    """What marching cubes sees, [N + 1, B, B, B] each: values (the mean vote; +1 where carved)
    and validity (weight > 0); one unobserved block at the end for lookups that find none."""
    shape = (len(volume.blocks) + 1,) + volume.weight.shape[1:]
    values, valid = np.ones(shape, np.float32), np.zeros(shape, bool)
    np.divide(volume.weighted_sum, volume.weight, out=values[:-1], where=volume.weight > 0)
    values[:-1][carved(volume, params)] = 1.0
    np.greater(volume.weight, 0, out=valid[:-1])
    return values, valid


def _tile_blocks(per_block: np.ndarray, n: int) -> np.ndarray:
    """n^3 blocks [n^3, B, B, B] (row-major over the group) laid out as one [nB, nB, nB]."""
    b = per_block.shape[1]
    return per_block.reshape(n, n, n, b, b, b).transpose(0, 3, 1, 4, 2, 5).reshape((n * b,) * 3)


def _clip_to_grid(valid: np.ndarray, origin: np.ndarray, grid: BlockGrid) -> np.ndarray:
    """Points past the grid's last point (storage of the last blocks) are not valid."""
    inside = [origin[a] + np.arange(valid.shape[a]) < grid.resolution for a in range(3)]
    return valid & inside[0][:, None, None] & inside[1][None, :, None] & inside[2][None, None, :]

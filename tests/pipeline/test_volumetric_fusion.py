import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from pipeline.block_grid import BlockGrid
from pipeline.cameras import Camera, look_at
from pipeline.contraction import contract, uncontract
from pipeline.errors import ConfigError, InputError
from pipeline.fusion_blocks import touched_blocks
from pipeline.rays import camera_rays, project
from pipeline.volumetric_fusion import (
    FusionParams,
    carved,
    empty_volume,
    extract_mesh,
    fuse_blocks,
    fuse_depth_maps,
    integrate_view,
    merge_volumes,
    touched_by_views,
)
from tests.pipeline.fusion_scenes import depth_maps, orbit, sphere

UNIT_GRID = BlockGrid(65, 8, -1.0, 1.0)  # voxel 1/32


def grid_points(volume) -> np.ndarray:
    """[N, B, B, B, 3] contracted coordinates of every stored point."""
    b = volume.grid.block_cells
    local = np.stack(np.meshgrid(*[np.arange(b)] * 3, indexing="ij"), -1)
    index = volume.blocks[:, None, None, None, :] * b + local[None]
    return volume.grid.lo + index * volume.grid.voxel


@pytest.fixture(scope="module")
def fused_sphere():
    cameras = orbit(12, 128, 96)
    depths = depth_maps(sphere(), cameras)
    return cameras, depths, fuse_depth_maps(depths, cameras, UNIT_GRID)


def test_fused_plane_matches_its_signed_distance_in_the_band():
    # The plane z = 0.1 x - 0.05 seen from above at up to ~35 degrees off its normal: the
    # projective (along-the-ray) distance each view votes is the true distance / cos(angle).
    normal = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    plane = trimesh.Trimesh(
        [[-3, -3, -0.35], [3, -3, 0.25], [3, 3, 0.25], [-3, 3, -0.35]], [[0, 1, 2], [0, 2, 3]]
    )
    cameras = orbit(6, 128, 96, elevations=(60, 80))
    volume = fuse_depth_maps(depth_maps(plane, cameras), cameras, UNIT_GRID)
    points = grid_points(volume)
    truth = (points - [0, 0, -0.05]) @ normal / volume.truncation
    band = (volume.weight > 0) & (np.abs(truth) < 0.9) & (np.abs(points[..., :2]) < 0.6).all(-1)
    fused, truth = volume.tsdf[band], truth[band]
    assert band.sum() > 5000
    far = np.abs(truth) > 0.2
    assert np.all(np.sign(fused[far]) == np.sign(truth[far]))
    assert np.all(np.abs(fused - truth) <= 0.1 + 0.35 * np.abs(truth))


def test_fused_sphere_mesh_is_closed_and_on_the_sphere(fused_sphere):
    _, _, volume = fused_sphere
    vertices, faces = extract_mesh(volume)
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    assert mesh.is_watertight and mesh.euler_number == 2
    assert mesh.volume > 0  # normals towards free space
    error = np.abs(np.linalg.norm(vertices, axis=1) - 0.5) / UNIT_GRID.voxel
    assert error.mean() < 0.25 and error.max() < 0.8


def test_fused_sphere_tsdf_has_the_sign_of_the_true_distance(fused_sphere):
    _, _, volume = fused_sphere
    truth = (np.linalg.norm(grid_points(volume), axis=-1) - 0.5) / volume.truncation
    observed = (volume.weight > 0) & (np.abs(truth) > 1 / 3)  # farther than one voxel
    empty = carved(volume)
    assert not empty[observed & (truth < -1 / 3)].any()  # nothing inside the solid is carved
    values = np.where(empty, 1.0, volume.tsdf)
    assert np.all(np.sign(values[observed]) == np.sign(truth[observed]))


def brute_force_votes(blocks, grid, depths, cameras, params):
    """Every allocated voxel projected into every view, one at a time (module docstring):
    band votes everywhere, free votes where the band votes say inside."""
    b, mu = grid.block_cells, params.truncation_voxels * grid.voxel
    shape = (len(blocks), b, b, b)
    total, weight, band, free = (np.zeros(shape) for _ in range(4))
    for n, block in enumerate(blocks):
        corners = grid.lo + (block * b + np.array([[0, 0, 0], [b - 1] * 3])) * grid.voxel
        in_ball = np.linalg.norm(np.abs(corners).max(axis=0)) <= 1
        for depth, camera in zip(depths, cameras, strict=True):
            for local in np.ndindex(b, b, b):
                contracted = grid.lo + (block * b + np.array(local)) * grid.voxel
                point = uncontract(contracted)
                ray = (point - camera.centre) / np.linalg.norm(point - camera.centre)
                uv, z = project(camera, point[None])
                col, row = np.floor(uv[0]).astype(int)
                if z[0] <= 0 or not (0 <= col < camera.width and 0 <= row < camera.height):
                    continue
                d = depth[row, col]
                if not d > 0:  # 0 or NaN: unknown
                    continue
                t = (d - z[0]) * np.linalg.norm(point - camera.centre) / z[0]  # world, on the ray
                if np.isfinite(t) and not in_ball:  # the contracted chord to the surface point
                    t = np.copysign(np.linalg.norm(contract(point + t * ray) - contracted), t)
                t /= mu
                if t > 1:
                    free[n][local] += 1
                elif t >= -1:
                    w = min(1 + t, 1) if params.weighting == "linear" else 1.0
                    total[n][local] += w * t
                    weight[n][local] += w
                    band[n][local] += 1
    free[total >= 0] = 0
    return total, weight, band, free


@pytest.mark.parametrize("weighting", ["linear", "constant"])
def test_vectorised_votes_equal_a_brute_force_loop(weighting):
    # On [-2, 2]^3 with a surface beyond the unit ball, unknown pixels and misses.
    grid = BlockGrid(17, 4, -2.0, 2.0)
    mesh = trimesh.util.concatenate(
        [trimesh.creation.icosphere(3, radius=0.6), trimesh.creation.box([6, 6, 0.2])]
    )
    mesh.apply_translation([0.05, -0.02, -0.3])
    cameras = orbit(3, 24, 18, radius=2.0, elevations=(35, 55))
    depths = depth_maps(mesh, cameras)
    depths[0][:4, :4] = np.nan
    depths[1][-3:, :] = 0.0
    params = FusionParams(weighting=weighting, threads=2, chunk_blocks=3)
    volume = fuse_depth_maps(depths, cameras, grid, params)
    assert (np.linalg.norm(grid_points(volume), axis=-1) > 1).any()
    expected = brute_force_votes(volume.blocks, grid, depths, cameras, params)
    for got, want in zip(
        (volume.weighted_sum, volume.weight, volume.band_votes, volume.free_votes),
        expected,
        strict=True,
    ):
        np.testing.assert_allclose(got, want, atol=2e-4)


def recall(mesh_vertices, mesh_faces, surface: trimesh.Trimesh, tolerance: float) -> float:
    """The fraction of points sampled on `surface` within `tolerance` of the mesh."""
    if len(mesh_faces) == 0:
        return 0.0
    fused = trimesh.Trimesh(mesh_vertices, mesh_faces, process=False).sample(20000, seed=0)
    truth = trimesh.sample.sample_surface(surface, 4000, seed=0)[0]
    return float(np.mean(cKDTree(fused).query(truth)[0] < tolerance))


def test_free_space_carving_removes_a_floater_seen_in_one_view():
    cameras = orbit(12, 128, 96)
    depths = depth_maps(sphere(), cameras)
    depths[0][40:56, 56:72] -= 0.7  # a patch floating 0.7 in front of the sphere, in one view
    origins, dirs = camera_rays(cameras[0])
    floater = origins + dirs * (depths[0] / (dirs @ cameras[0].forward))[..., None]
    floater = cKDTree(floater[40:56, 56:72].reshape(-1, 3))

    kept = FusionParams(carve_min_views=len(cameras) + 1)  # carving off
    vertices, _ = extract_mesh(fuse_depth_maps(depths, cameras, UNIT_GRID, kept), kept)
    assert (floater.query(vertices)[0] < UNIT_GRID.voxel).sum() > 20

    volume = fuse_depth_maps(depths, cameras, UNIT_GRID)
    vertices, faces = extract_mesh(volume)
    assert floater.query(vertices)[0].min() > 2 * UNIT_GRID.voxel
    # The floater reaches past the unit ball: grid points are contracted, the floater is not.
    points = uncontract(grid_points(volume)).reshape(-1, 3)
    near = floater.query(points)[0].reshape(volume.weight.shape) < UNIT_GRID.voxel
    inside = near & (volume.weighted_sum < 0)  # behind the floater, by view 0's band votes
    assert inside.sum() > 20 and carved(volume)[inside].mean() > 0.9
    # The sphere stays (the patch hid a little of it from view 0 only).
    assert recall(vertices, faces, sphere(), UNIT_GRID.voxel) > 0.99


def test_unobserved_voxels_make_no_surface_behind_a_single_view_plane():
    height = 0.02  # between grid points
    plane = trimesh.Trimesh(
        [[-3, -3, height], [3, -3, height], [3, 3, height], [-3, 3, height]], [[0, 1, 2], [0, 2, 3]]
    )
    camera = orbit(1, 96, 72, radius=1.5, elevations=(90 - 1e-3,))[0]
    volume = fuse_depth_maps(depth_maps(plane, [camera]), [camera], UNIT_GRID)
    # Observed voxels deep in the band, next to unobserved ones: a sign change there would be
    # a second, false surface.
    assert (volume.tsdf[volume.weight > 0] < -0.75).sum() > 1000
    vertices, faces = extract_mesh(volume)
    assert len(faces) > 1000
    assert np.abs(vertices[:, 2] - height).max() < 0.05 * UNIT_GRID.voxel


def test_a_thin_plate_two_voxels_thick_survives():
    size = np.array([1.0, 0.8, 2 * UNIT_GRID.voxel])
    pose = trimesh.transformations.rotation_matrix(0.3, [1, 0.2, 0])
    plate = trimesh.creation.box(size, pose)
    cameras = orbit(12, 128, 96)
    volume = fuse_depth_maps(depth_maps(plate, cameras), cameras, UNIT_GRID)
    vertices, faces = extract_mesh(volume)
    assert recall(vertices, faces, plate, UNIT_GRID.voxel) > 0.95
    # No blob either: every vertex within about a voxel of the plate.
    local = np.abs((vertices - pose[:3, 3]) @ pose[:3, :3]) - size / 2
    outside = np.linalg.norm(np.maximum(local, 0), axis=1)
    assert outside.max() < 1.5 * UNIT_GRID.voxel


def test_allocation_grows_with_the_surface_not_the_grid():
    grid = BlockGrid(129, 8, -1.0, 1.0)  # 16^3 blocks of 8^3 voxels
    cameras = orbit(8, 128, 96)
    volume = fuse_depth_maps(depth_maps(sphere(), cameras), cameras, grid)
    area_in_block_faces = 4 * np.pi * 0.5**2 / (grid.block_cells * grid.voxel) ** 2
    assert area_in_block_faces < len(volume.blocks) < 3 * area_in_block_faces
    assert len(volume.blocks) < 0.15 * grid.num_blocks
    assert volume.weight.shape == (len(volume.blocks), 8, 8, 8)


def test_a_surface_beyond_the_unit_ball_is_fused_in_contracted_units():
    # Cameras at the centre of a world sphere of radius 1.6, looking out along the axes.
    grid = BlockGrid(65, 8, -2.0, 2.0)
    room = trimesh.creation.icosphere(subdivisions=5, radius=1.6)
    cameras = [
        Camera(32, 32, 32, 32, 64, 64, look_at(np.zeros(3), target, up))
        for target, up in [
            ((1, 0, 0), (0, 0, 1)),
            ((-1, 0, 0), (0, 0, 1)),
            ((0, 1, 0), (0, 0, 1)),
            ((0, -1, 0), (0, 0, 1)),
            ((0, 0, 1), (1, 0, 0)),
            ((0, 0, -1), (1, 0, 0)),
        ]
    ]
    volume = fuse_depth_maps(depth_maps(room, cameras), cameras, grid)
    rho = np.linalg.norm(grid_points(volume), axis=-1)
    surface = 2 - 1 / 1.6  # the sphere's contracted radius
    # Rays are radial, so each vote is the contracted radial distance: mu is 3 grid voxels here.
    band = (volume.weight > 0) & (np.abs(surface - rho) < 2 * grid.voxel)
    np.testing.assert_allclose(
        volume.tsdf[band] * volume.truncation, surface - rho[band], atol=0.25 * grid.voxel
    )
    vertices, _ = extract_mesh(volume)
    radial_scale = 1 / 1.6**2  # d rho / d r: one contracted voxel is 2.56 voxels of world
    error = np.abs(np.linalg.norm(vertices, axis=1) - 1.6) * radial_scale / grid.voxel
    assert error.max() < 0.25


def test_integrate_view_adds_one_view_in_place(fused_sphere):
    cameras, depths, volume = fused_sphere
    blocks = touched_blocks(depths[0], cameras[0], UNIT_GRID, volume.truncation)
    single = empty_volume(blocks, UNIT_GRID, volume.truncation)
    integrate_view(single, depths[0], cameras[0])
    assert single.band_votes.max() == 1 and (single.weight > 0).sum() > 2000
    assert not single.free_votes.any()  # free votes come after all band votes


def test_fusing_disjoint_block_subsets_and_merging_equals_the_whole_fusion(fused_sphere):
    cameras, depths, whole = fused_sphere
    blocks, touched = touched_by_views(depths, cameras, UNIT_GRID)
    assert np.array_equal(blocks, whole.blocks)
    # Three interleaved shards, as Ray tasks would get them.
    parts = [fuse_blocks(depths, cameras, UNIT_GRID, blocks[k::3], touched) for k in range(3)]
    merged = merge_volumes(parts[::-1])
    for name in ("blocks", "weighted_sum", "weight", "band_votes", "free_votes"):
        assert np.array_equal(getattr(merged, name), getattr(whole, name)), name
    with pytest.raises(InputError, match="share blocks"):
        merge_volumes([parts[0], parts[0]])


def test_the_fusion_does_not_depend_on_threads_or_chunks(fused_sphere):
    cameras, depths, whole = fused_sphere
    for threads, chunk_blocks in ((1, 256), (3, 5)):
        params = FusionParams(threads=threads, chunk_blocks=chunk_blocks)
        volume = fuse_depth_maps(depths, cameras, UNIT_GRID, params)
        for name in ("blocks", "weighted_sum", "weight", "band_votes", "free_votes"):
            assert np.array_equal(getattr(volume, name), getattr(whole, name)), name


def test_a_view_that_saw_no_surface_bands_nothing_and_still_carves(fused_sphere):
    cameras, depths, whole = fused_sphere
    assert len(touched_blocks(np.full_like(depths[0], np.inf), cameras[0], UNIT_GRID, 0.1)) == 0
    # A view that saw nothing but free space: no band votes of its own, free votes on the rest.
    blank = [np.full_like(depths[0], np.inf)] + list(depths[1:])
    volume = fuse_depth_maps(blank, cameras, UNIT_GRID)
    assert len(volume.blocks) > 0 and volume.band_votes.sum() < whole.band_votes.sum()
    assert volume.free_votes.sum() > whole.free_votes.sum()


def test_progress_reports_each_view_of_the_three_passes():
    cameras = orbit(3, 32, 24)
    calls = []
    fuse_depth_maps(
        depth_maps(sphere(), cameras), cameras, UNIT_GRID, progress=lambda *a: calls.append(a)
    )
    assert calls == [(k, 9) for k in range(1, 10)]


def test_bad_inputs_are_the_users_to_fix():
    cameras = orbit(2, 32, 24)
    depths = [np.ones((24, 32)), np.ones((24, 32))]
    with pytest.raises(InputError, match="2 depth maps for 1 cameras"):
        fuse_depth_maps(depths, cameras[:1], UNIT_GRID)
    with pytest.raises(InputError, match="depth map 1 is"):
        fuse_depth_maps([depths[0], np.ones((10, 10))], cameras, UNIT_GRID)
    with pytest.raises(InputError, match="negative"):
        fuse_depth_maps([depths[0], -depths[1]], cameras, UNIT_GRID)
    with pytest.raises(InputError, match="at least one"):
        fuse_depth_maps([], [], UNIT_GRID)
    for bad in ({"truncation_voxels": 0}, {"weighting": "cubic"}, {"carve_fraction": 0}):
        with pytest.raises(ConfigError):
            FusionParams(**bad)

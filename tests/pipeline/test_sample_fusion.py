"""Fusion on the bundled sample's own geometry: given right depth maps, the rods and wires
survive (issue 5's "thin structures must survive"). What a BOG job loses of them is then the
opacity field's to find, not fusion's to keep."""

import numpy as np

from pipeline import rasteriser
from pipeline.block_grid import BlockGrid
from pipeline.fusion_blocks import coarse_pixels
from pipeline.geometry_metrics import TrueSurface, chamfer, thin_recall
from pipeline.sample_scene import build_scene, orbit_cameras
from pipeline.scene_normalization import normalize_scene
from pipeline.volumetric_fusion import FusionParams, extract_mesh, fuse_depth_maps

RESOLUTION = 512  # the `preview` preset's fusion grid


def test_fusing_the_samples_true_depths_keeps_its_thin_structures():
    scene = build_scene(0)
    truth = TrueSurface(scene.vertices, scene.faces, scene.thin_faces)
    # The sample's views at `preview`'s size (480 x 360 photos, downscaled 2x), in the
    # normalised frame a job fuses in.
    cameras = orbit_cameras(48, 240, 180)
    transform = normalize_scene(cameras)
    cameras = [transform.apply_to_camera(camera) for camera in cameras]
    depths = rasteriser.depth_maps(transform.to_normalized(scene.vertices), scene.faces, cameras)
    grid, params = BlockGrid(RESOLUTION, 8), FusionParams()
    truncation = params.truncation_voxels * grid.voxel
    # As the mesh stage does: pixels too coarse for the grid's blocks carry no vote.
    depths = [
        np.where(coarse_pixels(d, c, grid, truncation), 0.0, d)
        for d, c in zip(depths, cameras, strict=True)
    ]
    vertices, faces = extract_mesh(fuse_depth_maps(depths, cameras, grid, params), params)
    world = transform.to_world(vertices.astype(np.float64))

    voxel = grid.voxel / transform.scale  # inside the unit ball, where the scene's objects are
    recall = thin_recall(world, faces, truth, 2 * voxel, points=20_000)
    scores = chamfer(world, faces, truth, points=50_000)
    # Measured: recall 0.82, accuracy 0.02 % of the diagonal. The BOG `preview` job's fused
    # mesh: 0.022 and 0.42 %; BakedSDF's R = 512 mesh: 0.219 and 0.31 % (kiln geometry).
    assert recall > 0.7
    assert scores["accuracy"] < 0.001

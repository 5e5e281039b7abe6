"""Small scenes for the fusion tests: cameras around a target, and Embree depth maps."""

import numpy as np
import trimesh

from pipeline import rasteriser
from pipeline.cameras import Camera, look_at


def orbit(views, width, height, radius=2.5, elevations=(-50, 0, 50), target=(0, 0, 0), fov=60):
    """Cameras around `target` looking at it, the elevation cycling through `elevations`."""
    focal = 0.5 * width / np.tan(np.radians(fov / 2))
    target = np.asarray(target, float)
    cameras = []
    for k in range(views):
        azimuth = 2 * np.pi * k / views + 0.3
        up = np.radians(elevations[k % len(elevations)])
        out = np.array([np.cos(up) * np.cos(azimuth), np.cos(up) * np.sin(azimuth), np.sin(up)])
        c2w = look_at(target + radius * out, target)
        cameras.append(Camera(focal, focal, width / 2, height / 2, width, height, c2w))
    return cameras


def depth_maps(mesh: trimesh.Trimesh, cameras) -> list[np.ndarray]:
    """z-depth of the first hit per pixel centre (inf where the ray misses), float64."""
    return [d.astype(np.float64) for d in rasteriser.depth_maps(mesh.vertices, mesh.faces, cameras)]


def sphere() -> trimesh.Trimesh:
    """The sphere of radius 0.5 at the origin."""
    return trimesh.creation.icosphere(subdivisions=4, radius=0.5)

import numpy as np
import pytest
import ray
import trimesh

from pipeline.cameras import Camera, look_at
from pipeline.rasteriser import rasterise
from pipeline.raycast import RayCaster
from workers.rasterisation import rasterise_on_ray


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield
    ray.shutdown()


def covered_pixels(_: int, raster) -> int:
    return int(raster.covered.sum())


def test_views_sharded_over_tasks_give_the_in_process_rasters():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.6)
    cameras = [
        Camera(
            50.0, 50.0, 32.0, 24.0, 64, 48, look_at((3 * np.cos(a), 3 * np.sin(a), 0.4), (0, 0, 0))
        )
        for a in np.linspace(0, 2 * np.pi, 7, endpoint=False)
    ]
    seen, figures = rasterise_on_ray(mesh.vertices, mesh.faces, cameras, views_per_task=3)
    assert figures.tasks == 3
    caster = RayCaster(mesh.vertices, mesh.faces, threads=1)
    for camera, ids in zip(cameras, seen, strict=True):
        assert np.array_equal(ids, rasterise(caster, camera).seen_faces())
    counts, _ = rasterise_on_ray(mesh.vertices, mesh.faces, cameras, reduce=covered_pixels)
    assert counts == [int(rasterise(caster, c).covered.sum()) for c in cameras]

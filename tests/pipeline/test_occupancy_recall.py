"""Recall of occupied voxels: against brute force over every voxel of a small grid."""

import numpy as np
import pytest

from pipeline.occupancy_recall import cube_distance, nearby_voxels, occupancy_recall
from pipeline.voxel_traversal import voxel_centre, voxel_size

R = 16


def ball(voxels: np.ndarray) -> np.ndarray:
    """Occupied: the voxels whose centres lie within 0.6 of (0.1, 0, 0)."""
    centres = np.asarray(voxel_centre(voxels, R))
    return np.linalg.norm(centres - np.array([0.1, 0.0, 0.0]), axis=-1) < 0.6


def brute_force(points: np.ndarray, occupied, radius: float) -> float:
    every = np.stack(np.meshgrid(*[np.arange(R)] * 3, indexing="ij"), -1).reshape(-1, 3)
    full = every[occupied(every)]
    distance = cube_distance(points[:, None, :], full[None], R).min(axis=1)
    return float(np.mean(distance <= radius * voxel_size(R)))


@pytest.mark.parametrize("radius", [0.0, 0.5, 2.0, 2.7])
def test_recall_equals_brute_force_over_every_voxel(radius):
    points = np.random.default_rng(0).uniform(-1.6, 1.6, (3000, 3))
    expected = brute_force(points, ball, radius)
    assert 0.02 < expected < 0.95  # the points straddle the ball's boundary
    assert occupancy_recall(points, ball, R, radius, chunk=700) == expected


def test_only_voxels_near_the_points_are_evaluated():
    calls = []

    def counted(voxels):
        calls.append(len(voxels))
        return ball(voxels)

    points = np.array([[0.0, 0.0, 0.0], [0.01, 0.0, 0.0], [1.5, 1.5, 1.5]])
    occupancy_recall(points, counted, R, 2.0)
    voxels, near = nearby_voxels(points, R, 2.0)
    assert sum(calls) == len(voxels) == len(np.unique(voxels, axis=0))
    assert len(voxels) < 2 * 7**3  # two neighbourhoods (the first two points share one)
    distance = cube_distance(points[near[:, 0]], voxels[near[:, 1]], R)
    assert np.all(distance <= 2.0 * voxel_size(R))


def test_points_far_outside_the_grid_are_not_recalled():
    points = np.array([[3.0, 0.0, 0.0], [0.1, 0.0, 0.0]])
    assert occupancy_recall(points, lambda v: np.ones(len(v), bool), R) == 0.5


def test_nothing_occupied_recalls_nothing():
    points = np.random.default_rng(1).uniform(-1, 1, (100, 3))
    assert occupancy_recall(points, lambda v: np.zeros(len(v), bool), R) == 0.0

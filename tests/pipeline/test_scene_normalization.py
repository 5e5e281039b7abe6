"""Scene normalisation: the focus goes to the origin, up to +z, the seen ball to radius 1."""

import numpy as np

from pipeline.cameras import Camera, look_at
from pipeline.scene_normalization import (
    SceneTransform,
    focus_point,
    normalize_scene,
    roi_radius,
    up_rotation,
)


def orbit(target, radius, up, count=12) -> list[Camera]:
    up = np.asarray(up, float) / np.linalg.norm(up)
    a = np.cross(up, [1.0, 0.3, 0.1])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    cams = []
    for k in range(count):
        angle = 2 * np.pi * k / count
        eye = target + radius * (np.cos(angle) * a + np.sin(angle) * b) + 0.5 * radius * up
        cams.append(Camera(200, 200, 100, 80, 200, 160, look_at(eye, target, up)))
    return cams


def test_focus_of_an_orbit_is_its_target():
    target = np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(focus_point(orbit(target, 4.0, [0, 1, 1])), target, atol=1e-9)


def test_up_rotation_maps_camera_up_to_z():
    cams = orbit(np.zeros(3), 3.0, [1.0, 2.0, 0.5])
    rot = up_rotation(cams)
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-12)
    up = -np.mean([c.rotation[:, 1] for c in cams], axis=0)
    np.testing.assert_allclose(rot @ (up / np.linalg.norm(up)), [0, 0, 1], atol=1e-12)


def test_normalised_cameras_see_the_unit_ball():
    target = np.array([5.0, 1.0, -3.0])
    cams = orbit(target, 10.0, [0, 0, 1])
    transform = normalize_scene(cams)
    normalised = [transform.apply_to_camera(c) for c in cams]
    np.testing.assert_allclose(focus_point(normalised), 0.0, atol=1e-9)
    np.testing.assert_allclose(roi_radius(normalised, np.zeros(3)), 1.0, rtol=1e-9)


def test_transform_roundtrip_and_serialisation():
    transform = normalize_scene(orbit(np.array([1.0, 2.0, 3.0]), 4.0, [0.2, 0, 1]))
    points = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(transform.to_world(transform.to_normalized(points)), points)
    again = SceneTransform.from_dict(transform.to_dict())
    np.testing.assert_allclose(again.to_normalized(points), transform.to_normalized(points))


def test_camera_transform_keeps_projections():
    cams = orbit(np.array([1.0, 2.0, 3.0]), 4.0, [0, 0, 1])
    transform = normalize_scene(cams)
    from pipeline.rays import project

    points = np.random.default_rng(1).normal(size=(20, 3)) + [1.0, 2.0, 3.0]
    uv_world, _ = project(cams[3], points)
    uv_norm, _ = project(transform.apply_to_camera(cams[3]), transform.to_normalized(points))
    np.testing.assert_allclose(uv_norm, uv_world, atol=1e-9)


def test_points_widen_the_roi_but_not_past_the_cameras():
    cams = orbit(np.zeros(3), 4.0, [0, 0, 1])
    seen = roi_radius(cams, np.zeros(3))
    far_points = np.random.default_rng(2).normal(size=(500, 3)) * 100
    assert roi_radius(cams, np.zeros(3), far_points) <= np.linalg.norm(cams[0].centre) + 1e-9
    near_points = np.random.default_rng(3).normal(size=(500, 3)) * 0.01
    assert roi_radius(cams, np.zeros(3), near_points) == seen

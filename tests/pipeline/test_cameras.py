"""Camera conventions: OpenCV <-> OpenGL <-> COLMAP conversions are exact inverses."""

import numpy as np
import pytest

from pipeline.cameras import (
    Camera,
    look_at,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rotation_angle_deg,
)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def random_camera(rng: np.random.Generator) -> Camera:
    c2w = np.concatenate([random_rotation(rng), rng.normal(size=(3, 1))], axis=1)
    return Camera(500.0, 480.0, 320.5, 240.25, 640, 480, c2w)


@pytest.mark.parametrize("seed", range(5))
def test_quaternion_roundtrip(seed):
    rng = np.random.default_rng(seed)
    rot = random_rotation(rng)
    q = matrix_to_quaternion(rot)
    assert q[0] >= 0 and np.isclose(np.linalg.norm(q), 1.0)
    np.testing.assert_allclose(quaternion_to_matrix(q), rot, atol=1e-12)


def test_quaternion_of_half_turns_is_stable():
    for rot in (np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]), np.diag([-1.0, -1.0, 1.0])):
        np.testing.assert_allclose(quaternion_to_matrix(matrix_to_quaternion(rot)), rot, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_opengl_roundtrip_and_axes(seed):
    camera = random_camera(np.random.default_rng(seed))
    gl = camera.to_opengl()
    # OpenGL looks down -z and has +y up: the OpenCV forward is -z_gl, OpenCV down is -y_gl.
    np.testing.assert_allclose(gl[:3, 2], -camera.forward, atol=1e-12)
    np.testing.assert_allclose(gl[:3, 1], -camera.rotation[:, 1], atol=1e-12)
    back = Camera.from_opengl(gl, camera.fx, camera.fy, camera.cx, camera.cy, 640, 480)
    np.testing.assert_allclose(back.c2w, camera.c2w, atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_colmap_roundtrip_and_projection(seed):
    rng = np.random.default_rng(seed)
    camera = random_camera(rng)
    qvec, tvec = camera.to_colmap()
    back = Camera.from_colmap(qvec, tvec, camera.fx, camera.fy, camera.cx, camera.cy, 640, 480)
    np.testing.assert_allclose(back.c2w, camera.c2w, atol=1e-10)
    # COLMAP's x_cam = R x_world + t puts the camera centre at the origin.
    rot = quaternion_to_matrix(qvec)
    np.testing.assert_allclose(rot @ camera.centre + tvec, 0.0, atol=1e-10)


def test_look_at_points_forward_and_up():
    c2w = look_at([3.0, 0.0, 1.0], [0.0, 0.0, 0.0], up=[0.0, 0.0, 1.0])
    camera = Camera(100, 100, 50, 50, 100, 100, c2w)
    expected = -np.array([3.0, 0.0, 1.0]) / np.sqrt(10)
    np.testing.assert_allclose(camera.forward, expected, atol=1e-12)
    assert camera.rotation[:, 1] @ np.array([0, 0, 1.0]) < 0  # image down is world down
    np.testing.assert_allclose(camera.rotation.T @ camera.rotation, np.eye(3), atol=1e-12)


def test_resized_scales_intrinsics():
    camera = Camera(500.0, 500.0, 320.0, 240.0, 640, 480, np.eye(4))
    half = camera.scaled(0.5)
    assert (half.width, half.height, half.fx, half.cx, half.cy) == (320, 240, 250.0, 160.0, 120.0)


def test_rotation_angle():
    rot = quaternion_to_matrix([np.cos(0.5 * np.radians(30)), 0, 0, np.sin(0.5 * np.radians(30))])
    assert np.isclose(rotation_angle_deg(np.eye(3), rot), 30.0)


def test_bad_pose_shape_is_refused():
    with pytest.raises(ValueError, match="c2w"):
        Camera(1, 1, 0, 0, 1, 1, np.eye(3))

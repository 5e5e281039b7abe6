"""Pose alignment: a similarity-transformed copy of the cameras aligns back with zero error."""

import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from pipeline.cameras import Camera, look_at
from pipeline.pose_alignment import compare_to_reference, pose_errors, umeyama


def cameras(count=8) -> list[Camera]:
    out = []
    for k in range(count):
        a = 2 * np.pi * k / count
        eye = [4 * np.cos(a), 4 * np.sin(a), 1 + np.sin(2 * a)]
        out.append(Camera(100, 100, 50, 50, 100, 100, look_at(eye, [0, 0, 0.3])))
    return out


def transformed(cams, scale, rot, shift):
    return [
        c.with_pose(
            np.concatenate([rot @ c.rotation, (scale * rot @ c.centre + shift)[:, None]], 1)
        )
        for c in cams
    ]


def test_umeyama_matches_least_squares():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(40, 3))
    tgt = 2.5 * src @ Rotation.random(random_state=1).as_matrix().T + [1, 2, 3]
    tgt += rng.normal(scale=0.05, size=tgt.shape)
    fit = umeyama(src, tgt)

    def residual(p):
        return (p[0] * src @ Rotation.from_rotvec(p[1:4]).as_matrix().T + p[4:] - tgt).ravel()

    brute = least_squares(residual, x0=np.r_[1.0, np.zeros(6)])
    assert np.isclose(np.sum(brute.fun**2), np.sum((fit.apply(src) - tgt) ** 2), rtol=1e-6)


def test_similarity_copy_has_zero_error():
    truth = cameras()
    rot = Rotation.from_euler("xyz", [10, -40, 100], degrees=True).as_matrix()
    estimated = transformed(truth, 0.3, rot, np.array([5.0, -1.0, 2.0]))
    errors = pose_errors(estimated, truth)
    assert errors.centre.max() < 1e-9 and errors.rotation_deg.max() < 1e-5
    assert np.isclose(errors.alignment.scale, 1 / 0.3)


def test_perturbed_camera_shows_its_error():
    truth = cameras()
    estimated = list(truth)
    tilt = Rotation.from_euler("z", 2.0, degrees=True).as_matrix()
    estimated[3] = truth[3].with_pose(
        np.concatenate([tilt @ truth[3].rotation, truth[3].c2w[:, 3:]], 1)
    )
    summary = compare_to_reference(
        {f"v{k}": c for k, c in enumerate(estimated)}, {f"v{k}": c for k, c in enumerate(truth)}
    )
    assert np.isclose(summary["max_rotation_error_deg"], 2.0, atol=1e-6)
    assert summary["mean_centre_error"] < 1e-9 and summary["cameras"] == 8

"""Comparing estimated camera poses with ground truth, up to a similarity transform.

SfM recovers poses only up to scale, rotation and translation, so estimated camera centres are
first aligned to the true ones (Umeyama 1991, least squares), then the errors are measured:
centre distance and the angle of the relative rotation, per camera.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.cameras import Camera, rotation_angle_deg
from pipeline.colmap_model import read_model
from pipeline.errors import InputError
from pipeline.nerf_transforms import read_transforms
from pipeline.scene_normalization import focus_point


@dataclass(frozen=True)
class Similarity:
    """y = scale * rotation @ x + translation."""

    scale: float
    rotation: np.ndarray  # [3, 3]
    translation: np.ndarray  # [3]

    def apply(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points) @ self.rotation.T + self.translation


@dataclass(frozen=True)
class PoseErrors:
    """Per-camera errors after alignment; centre errors in ground-truth units."""

    centre: np.ndarray  # [N]
    rotation_deg: np.ndarray  # [N]
    alignment: Similarity

    def summary(self, reference_length: float) -> dict:
        """Means and maxima, centre errors also as a percentage of `reference_length`."""
        return {
            "cameras": len(self.centre),
            "mean_centre_error": float(self.centre.mean()),
            "max_centre_error": float(self.centre.max()),
            "mean_centre_error_percent": float(100 * self.centre.mean() / reference_length),
            "mean_rotation_error_deg": float(self.rotation_deg.mean()),
            "max_rotation_error_deg": float(self.rotation_deg.max()),
        }


def umeyama(source: np.ndarray, target: np.ndarray) -> Similarity:
    """The similarity minimising sum |target - (s R source + t)|^2; points [N, 3], N >= 3."""
    mu_s, mu_t = source.mean(axis=0), target.mean(axis=0)
    src, tgt = source - mu_s, target - mu_t
    cov = tgt.T @ src / len(source)
    u, d, vt = np.linalg.svd(cov)
    sign = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        sign[2, 2] = -1.0  # a reflection is not a rotation
    rotation = u @ sign @ vt
    scale = float(np.trace(np.diag(d) @ sign) / np.mean(np.sum(src**2, axis=1)))
    return Similarity(scale, rotation, mu_t - scale * rotation @ mu_s)


def pose_errors(estimated: list[Camera], truth: list[Camera]) -> PoseErrors:
    """Align `estimated` to `truth` (same order) by their centres and measure the errors."""
    est_c = np.array([c.centre for c in estimated])
    true_c = np.array([c.centre for c in truth])
    alignment = umeyama(est_c, true_c)
    centre = np.linalg.norm(alignment.apply(est_c) - true_c, axis=1)
    rotation = np.array(
        [
            rotation_angle_deg(alignment.rotation @ e.rotation, t.rotation)
            for e, t in zip(estimated, truth, strict=True)
        ]
    )
    return PoseErrors(centre, rotation, alignment)


def read_reference_cameras(path: Path) -> dict[str, Camera]:
    """Ground-truth cameras by image stem, from a `transforms.json` or a COLMAP model folder."""
    path = Path(path)
    if path.suffix == ".json":
        return {frame.image_path.stem: frame.camera for frame in read_transforms(path)}
    model = read_model(path)
    pairs = zip(model.names, model.cameras, strict=True)
    return {Path(name).stem: camera for name, camera in pairs}


def matched_pose_errors(estimated: dict[str, Camera], reference: dict[str, Camera]) -> PoseErrors:
    """`pose_errors` of the estimated cameras that have a reference (matched by image stem)."""
    common = sorted(set(estimated) & set(reference))
    if len(common) < 3:
        raise InputError(
            f"only {len(common)} estimated photos have a ground-truth camera; "
            "the ground truth must name the same photos"
        )
    return pose_errors([estimated[n] for n in common], [reference[n] for n in common])


def compare_to_reference(estimated: dict[str, Camera], reference: dict[str, Camera]) -> dict:
    """Errors of the estimated cameras that have a reference (matched by image stem).

    Centre errors are also given relative to the mean distance of the reference cameras from
    their focus point (the orbit radius of an orbit capture).
    """
    errors = matched_pose_errors(estimated, reference)
    truth = [reference[name] for name in sorted(set(estimated) & set(reference))]
    focus = focus_point(truth)
    mean_distance = float(np.mean([np.linalg.norm(c.centre - focus) for c in truth]))
    return {**errors.summary(mean_distance), "mean_camera_distance": mean_distance}

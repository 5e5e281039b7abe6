"""Scene normalisation: a similarity that puts the region the cameras look at in the unit ball.

Terms: the *focus* is the point closest (least squares) to all optical axes; the *region of
interest* is a ball around it, of radius `roi_radius` in input units; `SceneTransform` maps input
(world) coordinates to normalised ones, `x_n = scale * R (x - centre)`, with +z the cameras'
mean up direction. Everything after the poses stage works in normalised coordinates; meshes go
back to the input frame with `SceneTransform.to_world`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.cameras import Camera


@dataclass(frozen=True)
class SceneTransform:
    """x_normalised = scale * rotation @ (x_world - centre)."""

    centre: np.ndarray  # [3]
    rotation: np.ndarray  # [3, 3]
    scale: float

    @classmethod
    def identity(cls) -> SceneTransform:
        return cls(np.zeros(3), np.eye(3), 1.0)

    def to_normalized(self, points: np.ndarray) -> np.ndarray:
        """[..., 3] world points to normalised coordinates."""
        return self.scale * (np.asarray(points) - self.centre) @ self.rotation.T

    def to_world(self, points: np.ndarray) -> np.ndarray:
        """[..., 3] normalised points back to world coordinates."""
        return (np.asarray(points) / self.scale) @ self.rotation + self.centre

    def apply_to_camera(self, camera: Camera) -> Camera:
        """The camera in normalised coordinates (same intrinsics)."""
        rot = self.rotation @ camera.rotation
        centre = self.to_normalized(camera.centre)
        return camera.with_pose(np.concatenate([rot, centre[:, None]], axis=1))

    def to_dict(self) -> dict:
        return {
            "centre": self.centre.tolist(),
            "rotation": self.rotation.tolist(),
            "scale": self.scale,
        }

    @classmethod
    def from_dict(cls, data: dict) -> SceneTransform:
        return cls(np.array(data["centre"]), np.array(data["rotation"]), float(data["scale"]))


def focus_point(cameras: list[Camera]) -> np.ndarray:
    """[3] the point nearest to all optical axes, least squares.

    Falls back to the mean camera centre when the axes are (nearly) parallel.
    """
    system, rhs = np.zeros((3, 3)), np.zeros(3)
    for camera in cameras:
        d = camera.forward / np.linalg.norm(camera.forward)
        proj = np.eye(3) - np.outer(d, d)  # distance to the axis is |proj (x - c)|
        system += proj
        rhs += proj @ camera.centre
    if np.linalg.cond(system) > 1e6:
        return np.mean([c.centre for c in cameras], axis=0)
    return np.linalg.solve(system, rhs)


def up_rotation(cameras: list[Camera]) -> np.ndarray:
    """[3, 3] rotation taking the cameras' mean up direction (camera -y) to +z."""
    up = -np.mean([c.rotation[:, 1] for c in cameras], axis=0)
    up /= np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(up, z)
    sin, cos = np.linalg.norm(axis), float(up @ z)
    if sin < 1e-12:
        return np.eye(3) if cos > 0 else np.diag([1.0, -1.0, -1.0])
    k = axis / sin
    skew = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * skew + (1 - cos) * skew @ skew  # Rodrigues


def roi_radius(cameras: list[Camera], focus: np.ndarray, points: np.ndarray | None = None) -> float:
    """Radius of the region of interest around `focus`, in input units.

    Without points: the largest ball around the focus that every camera sees whole (distance
    times the sine of its half field of view). With sparse points (COLMAP's), the 90th
    percentile of their distances to the focus, if larger, but never past the mean camera
    distance: background points beyond the cameras belong to the contracted region.
    """
    distances = np.array([np.linalg.norm(c.centre - focus) for c in cameras])
    seen = float(np.min(distances * np.sin([c.half_fov() for c in cameras])))
    if points is None or len(points) < 10:
        return seen
    spread = float(np.percentile(np.linalg.norm(points - focus, axis=-1), 90))
    return max(seen, min(spread, float(np.mean(distances))))


def normalize_scene(cameras: list[Camera], points: np.ndarray | None = None) -> SceneTransform:
    """The transform that centres the focus, turns up to +z and scales the ROI to radius 1."""
    focus = focus_point(cameras)
    return SceneTransform(focus, up_rotation(cameras), 1.0 / roi_radius(cameras, focus, points))

"""The one camera model: a pinhole with its pose, in the COLMAP / OpenCV convention.

Terms, fixed once for the whole code base:
- camera frame (OpenCV / COLMAP): +x right, +y down, +z forward (the viewing direction).
- OpenGL / Blender frame (NeRF `transforms.json`): +x right, +y up, -z forward.
- `c2w` is camera-to-world, a [3, 4] matrix `[R | t]`: world = R @ cam + t; t is the centre.
- pixel coordinates: (u, v) = (column, row); the centre of pixel (i, j) is (i + 0.5, j + 0.5),
  as COLMAP defines it.
Images are undistorted before they become a `Camera` (the poses stage undistorts to PINHOLE), so
there are no distortion parameters here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Flips the y and z axes: turns an OpenCV camera frame into an OpenGL one and back.
_FLIP_YZ = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Camera:
    """A pinhole camera: intrinsics in pixels, pose as OpenCV camera-to-world, image size."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    c2w: np.ndarray = field(repr=False)  # [3, 4] float64

    def __post_init__(self) -> None:
        c2w = np.asarray(self.c2w, dtype=np.float64)
        if c2w.shape == (4, 4):
            c2w = c2w[:3]
        if c2w.shape != (3, 4):
            raise ValueError(f"c2w must be [3, 4] or [4, 4], got {c2w.shape}")
        object.__setattr__(self, "c2w", c2w)

    @property
    def rotation(self) -> np.ndarray:
        """[3, 3] camera-to-world rotation."""
        return self.c2w[:, :3]

    @property
    def centre(self) -> np.ndarray:
        """[3] camera centre in world coordinates."""
        return self.c2w[:, 3]

    @property
    def forward(self) -> np.ndarray:
        """[3] unit viewing direction (camera +z) in world coordinates."""
        return self.c2w[:, 2]

    @property
    def intrinsics(self) -> np.ndarray:
        """[3, 3] the matrix K."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def w2c(self) -> np.ndarray:
        """[3, 4] world-to-camera `[R^T | -R^T t]`, COLMAP's `cam_from_world`."""
        rot_t = self.rotation.T
        return np.concatenate([rot_t, -(rot_t @ self.centre)[:, None]], axis=1)

    def half_fov(self) -> float:
        """The smaller of the horizontal and vertical half fields of view, radians."""
        return float(min(np.arctan2(self.width / 2, self.fx), np.arctan2(self.height / 2, self.fy)))

    def scaled(self, factor: float) -> Camera:
        """The same camera for an image resized by `factor` (0.5 halves width and height)."""
        return self.resized(round(self.width * factor), round(self.height * factor))

    def resized(self, width: int, height: int) -> Camera:
        """The same camera for the image resized to `width` x `height` pixels."""
        sx, sy = width / self.width, height / self.height
        return Camera(
            self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height, self.c2w
        )

    def to_dict(self, name: str | None = None) -> dict:
        """JSON-able: intrinsics, size and `c2w` as 3 rows of 4 (the viewer reads this too)."""
        out = {"name": name} if name is not None else {}
        out.update({k: float(getattr(self, k)) for k in ("fx", "fy", "cx", "cy")})
        out.update(width=int(self.width), height=int(self.height), c2w=self.c2w.tolist())
        return out

    @classmethod
    def from_dict(cls, data: dict) -> Camera:
        """The inverse of `to_dict` (a `name` is ignored)."""
        keys = ("fx", "fy", "cx", "cy")
        return cls(
            *(float(data[k]) for k in keys),
            int(data["width"]),
            int(data["height"]),
            np.asarray(data["c2w"], dtype=np.float64),
        )

    def with_pose(self, c2w: np.ndarray) -> Camera:
        """The same intrinsics at another pose."""
        return Camera(self.fx, self.fy, self.cx, self.cy, self.width, self.height, c2w)

    # -- conventions ---------------------------------------------------------------------------

    @classmethod
    def from_opengl(
        cls, c2w_gl: np.ndarray, fx: float, fy: float, cx: float, cy: float, width: int, height: int
    ) -> Camera:
        """From an OpenGL / Blender camera-to-world (a NeRF `transform_matrix`)."""
        c2w_gl = np.asarray(c2w_gl, dtype=np.float64)[:3]
        c2w = np.concatenate([c2w_gl[:, :3] @ _FLIP_YZ, c2w_gl[:, 3:]], axis=1)
        return cls(fx, fy, cx, cy, width, height, c2w)

    def to_opengl(self) -> np.ndarray:
        """[4, 4] OpenGL / Blender camera-to-world (a NeRF `transform_matrix`)."""
        out = np.eye(4)
        out[:3, :3] = self.rotation @ _FLIP_YZ
        out[:3, 3] = self.centre
        return out

    @classmethod
    def from_colmap(
        cls,
        qvec_wxyz: np.ndarray,
        tvec: np.ndarray,
        fx: float,
        fy: float,
        cx: float,
        cy: float,
        width: int,
        height: int,
    ) -> Camera:
        """From COLMAP's world-to-camera quaternion (w, x, y, z) and translation."""
        rot_w2c = quaternion_to_matrix(np.asarray(qvec_wxyz, dtype=np.float64))
        tvec = np.asarray(tvec, dtype=np.float64)
        c2w = np.concatenate([rot_w2c.T, (-rot_w2c.T @ tvec)[:, None]], axis=1)
        return cls(fx, fy, cx, cy, width, height, c2w)

    def to_colmap(self) -> tuple[np.ndarray, np.ndarray]:
        """COLMAP's world-to-camera (qvec (w, x, y, z), tvec)."""
        w2c = self.w2c
        return matrix_to_quaternion(w2c[:, :3]), w2c[:, 3].copy()


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = (0.0, 0.0, 1.0)) -> np.ndarray:
    """[3, 4] OpenCV camera-to-world at `eye` looking at `target`, with `up` pointing up.

    `up` must not be parallel to the viewing direction.
    """
    eye, target, up = (np.asarray(a, dtype=np.float64) for a in (eye, target, up))
    forward = target - eye
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, up)
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward, eye], axis=1)


def quaternion_to_matrix(q_wxyz: np.ndarray) -> np.ndarray:
    """[3, 3] rotation of a quaternion (w, x, y, z); normalised first."""
    w, x, y, z = np.asarray(q_wxyz, dtype=np.float64) / np.linalg.norm(q_wxyz)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z), w >= 0, of a [3, 3] rotation (Shepperd's method, stable)."""
    m = np.asarray(rot, dtype=np.float64)
    trace = np.trace(m)
    diag = np.diag(m)
    k = int(np.argmax([trace, *diag]))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + trace)
        q = [s / 4, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = k - 1
        j, k2 = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k2, k2])
        q = np.zeros(4)
        q[0] = (m[k2, j] - m[j, k2]) / s
        q[1 + i] = s / 4
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k2] = (m[k2, i] + m[i, k2]) / s
    q = np.asarray(q, dtype=np.float64)
    return q if q[0] >= 0 else -q


def rotation_angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """The angle of the relative rotation between two [3, 3] rotations, degrees."""
    cos = (np.trace(np.asarray(rot_a).T @ np.asarray(rot_b)) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))

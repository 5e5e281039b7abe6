"""COLMAP sparse models: read one (binary or text, through pycolmap) and write the text form.

A model's cameras must be pinhole (PINHOLE or SIMPLE_PINHOLE) to become Kiln `Camera`s; the poses
stage undistorts to PINHOLE before it gets here.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.cameras import Camera
from pipeline.errors import InputError

_PINHOLE_MODELS = ("PINHOLE", "SIMPLE_PINHOLE")


@dataclass(frozen=True)
class ColmapModel:
    """The registered images of a sparse model, sorted by name, and its 3D points."""

    names: list[str]
    cameras: list[Camera]
    points: np.ndarray  # [P, 3] world positions
    point_colors: np.ndarray  # [P, 3] uint8
    point_errors: np.ndarray  # [P] mean reprojection error, pixels


def is_model_dir(path: Path) -> bool:
    """True if `path` holds a COLMAP model (binary or text)."""
    path = Path(path)
    return any((path / f"cameras.{ext}").exists() for ext in ("bin", "txt"))


def read_model(path: Path) -> ColmapModel:
    """Read a sparse model directory; raise InputError if it is missing or not pinhole."""
    import pycolmap

    path = Path(path)
    if not is_model_dir(path):
        raise InputError(f"{path} is not a COLMAP model: expected cameras.bin or cameras.txt")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises bare RuntimeErrors for malformed files
        raise InputError(f"cannot read the COLMAP model in {path}: {err}") from err
    cameras, names = [], []
    for image in sorted(rec.images.values(), key=lambda im: im.name):
        if not image.has_pose:
            continue
        cameras.append(_camera_of(rec.cameras[image.camera_id], image))
        names.append(image.name)
    if not names:
        raise InputError(f"the COLMAP model in {path} has no registered images")
    points3d = [rec.points3D[i] for i in sorted(rec.point3D_ids())]  # stable order
    points = np.array([p.xyz for p in points3d], dtype=np.float64).reshape(-1, 3)
    colors = np.array([p.color for p in points3d], dtype=np.uint8).reshape(-1, 3)
    errors = np.array([p.error for p in points3d], dtype=np.float64)
    return ColmapModel(names, cameras, points, colors, errors)


def _camera_of(colmap_camera, image) -> Camera:
    model = colmap_camera.model_name
    if model not in _PINHOLE_MODELS:
        raise InputError(
            f"camera model {model} has lens distortion; undistort the images first "
            "(`kiln poses` does this) or give a PINHOLE model"
        )
    params = colmap_camera.params
    if model == "SIMPLE_PINHOLE":
        fx = fy = params[0]
        cx, cy = params[1], params[2]
    else:
        fx, fy, cx, cy = params
    w2c = image.cam_from_world().matrix()
    c2w = np.concatenate([w2c[:, :3].T, (-w2c[:, :3].T @ w2c[:, 3])[:, None]], axis=1)
    return Camera(
        float(fx),
        float(fy),
        float(cx),
        float(cy),
        int(colmap_camera.width),
        int(colmap_camera.height),
        c2w,
    )


def write_text_model(
    path: Path,
    cameras: list[Camera],
    names: list[str],
    points: np.ndarray | None = None,
    point_colors: np.ndarray | None = None,
) -> None:
    """Write `cameras.txt`, `images.txt` and `points3D.txt` (points without tracks).

    One PINHOLE camera per distinct intrinsics; images get ids 1..N in the given order.
    """
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    intrinsics_ids: dict[tuple, int] = {}
    image_lines = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D (none)"]
    for image_id, (camera, name) in enumerate(zip(cameras, names, strict=True), start=1):
        key = (camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        camera_id = intrinsics_ids.setdefault(key, len(intrinsics_ids) + 1)
        qvec, tvec = camera.to_colmap()
        values = " ".join(f"{v:.17g}" for v in (*qvec, *tvec))
        image_lines += [f"{image_id} {values} {camera_id} {name}", ""]
    camera_lines = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]"]
    for (width, height, fx, fy, cx, cy), camera_id in intrinsics_ids.items():
        camera_lines.append(
            f"{camera_id} PINHOLE {width} {height} {fx:.17g} {fy:.17g} {cx:.17g} {cy:.17g}"
        )
    point_lines = ["# POINT3D_ID X Y Z R G B ERROR TRACK[]"]
    if points is not None:
        colors = point_colors if point_colors is not None else np.full((len(points), 3), 128)
        for point_id, (xyz, rgb) in enumerate(zip(points, colors, strict=True), start=1):
            point_lines.append(
                f"{point_id} {xyz[0]:.9g} {xyz[1]:.9g} {xyz[2]:.9g} "
                f"{int(rgb[0])} {int(rgb[1])} {int(rgb[2])} 0"
            )
    (path / "cameras.txt").write_text("\n".join(camera_lines) + "\n")
    (path / "images.txt").write_text("\n".join(image_lines) + "\n")
    (path / "points3D.txt").write_text("\n".join(point_lines) + "\n")

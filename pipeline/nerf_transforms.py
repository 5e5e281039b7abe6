"""NeRF `transforms.json`: read and write cameras in the Blender / OpenGL convention.

Accepts the original NeRF form (`camera_angle_x`, optional `camera_angle_y`, image size read from
the images) and the instant-ngp / nerfstudio form (`fl_x`, `fl_y`, `cx`, `cy`, `w`, `h`), at the
top level or per frame. `file_path` may omit the extension (NeRF-synthetic writes `./train/r_0`).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.cameras import Camera
from pipeline.errors import InputError

_IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".JPG", ".PNG", ".JPEG", ".webp", ".tif", ".tiff")


@dataclass(frozen=True)
class TransformsFrame:
    """One frame of a transforms file: its camera and the resolved image path."""

    camera: Camera
    image_path: Path


def read_transforms(path: Path) -> list[TransformsFrame]:
    """Frames of a `transforms.json`, cameras converted to the OpenCV convention."""
    path = Path(path)
    try:
        meta = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise InputError(f"cannot read {path}: {err}") from err
    frames = meta.get("frames")
    if not frames:
        raise InputError(f"{path} has no 'frames': is it a NeRF transforms.json?")
    return [_read_frame(path.parent, meta, frame) for frame in frames]


def _read_frame(root: Path, meta: dict, frame: dict) -> TransformsFrame:
    image_path = _resolve_image(root, frame["file_path"])
    merged = {**meta, **frame}
    if "w" in merged and "h" in merged:
        width, height = int(merged["w"]), int(merged["h"])
    else:
        with Image.open(image_path) as im:
            width, height = im.size
    fx = _focal(merged, "fl_x", "camera_angle_x", width)
    fy = _focal(merged, "fl_y", "camera_angle_y", height, default=fx)
    cx = float(merged.get("cx", width / 2))
    cy = float(merged.get("cy", height / 2))
    camera = Camera.from_opengl(np.array(frame["transform_matrix"]), fx, fy, cx, cy, width, height)
    return TransformsFrame(camera, image_path)


def _focal(meta: dict, focal_key: str, angle_key: str, size: int, default=None) -> float:
    if focal_key in meta:
        return float(meta[focal_key])
    if angle_key in meta:
        return 0.5 * size / math.tan(0.5 * float(meta[angle_key]))
    if default is not None:
        return default
    raise InputError(f"transforms.json gives neither {focal_key!r} nor {angle_key!r}")


def _resolve_image(root: Path, file_path: str) -> Path:
    candidate = (root / file_path).resolve()
    if candidate.suffix and candidate.exists():
        return candidate
    for suffix in _IMAGE_SUFFIXES:
        with_suffix = candidate.with_name(candidate.name + suffix)
        if with_suffix.exists():
            return with_suffix
    raise InputError(f"transforms.json names an image that does not exist: {file_path}")


def write_transforms(path: Path, cameras: list[Camera], file_paths: list[str]) -> None:
    """Write cameras as a `transforms.json` (shared intrinsics at the top when all agree)."""
    first = cameras[0]
    shared = all(
        (c.fx, c.fy, c.cx, c.cy, c.width, c.height)
        == (first.fx, first.fy, first.cx, first.cy, first.width, first.height)
        for c in cameras
    )
    meta: dict = {}
    if shared:
        meta = _intrinsics_dict(first)
        meta["camera_angle_x"] = 2 * math.atan(0.5 * first.width / first.fx)
    frames = []
    for camera, file_path in zip(cameras, file_paths, strict=True):
        frame = {"file_path": file_path, "transform_matrix": camera.to_opengl().tolist()}
        if not shared:
            frame.update(_intrinsics_dict(camera))
        frames.append(frame)
    meta["frames"] = frames
    Path(path).write_text(json.dumps(meta, indent=2))


def _intrinsics_dict(camera: Camera) -> dict:
    return {
        "fl_x": camera.fx,
        "fl_y": camera.fy,
        "cx": camera.cx,
        "cy": camera.cy,
        "w": camera.width,
        "h": camera.height,
    }

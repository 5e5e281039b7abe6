"""The one training dataset type, and its loaders.

A `Dataset` holds posed images in *normalised* coordinates (scene_normalization.py): images as
float32 RGB in [0, 1], one `Camera` each, and a train / test split. Loaders:
- `load_colmap(model_dir, image_dir)`: a COLMAP sparse model (binary or text) and its images;
- `load_transforms(path)`: a NeRF `transforms.json`, RGBA composited on a chosen background;
- `load_dataset(path)`: either of those, found from a folder or file; a bare folder of photos
  is an error that says to run the poses stage first (`kiln poses`), which writes a model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from PIL import Image

from pipeline.cameras import Camera
from pipeline.colmap_model import is_model_dir, read_model
from pipeline.config import DataConfig
from pipeline.errors import InputError
from pipeline.nerf_transforms import read_transforms
from pipeline.scene_normalization import SceneTransform, normalize_scene

_BACKGROUNDS = {"white": 1.0, "black": 0.0}


@dataclass(frozen=True)
class Dataset:
    """Posed images in normalised coordinates, with a train / test split."""

    names: list[str]
    images: list[np.ndarray]  # each [H, W, 3] float32 in [0, 1]
    cameras: list[Camera]  # normalised coordinates
    train: np.ndarray  # [N_train] indices into the lists above
    test: np.ndarray  # [N_test]
    transform: SceneTransform  # input (world) coordinates -> normalised
    points: np.ndarray | None = None  # [P, 3] sparse SfM points, normalised coordinates

    def __len__(self) -> int:
        return len(self.names)

    def subset(self, indices: np.ndarray) -> tuple[list[np.ndarray], list[Camera]]:
        """Images and cameras of the given indices."""
        return [self.images[i] for i in indices], [self.cameras[i] for i in indices]


def holdout_split(count: int, every: int) -> tuple[np.ndarray, np.ndarray]:
    """Train and test indices: every `every`-th image (0, every, 2 every, ...) is held out.

    `every = 0` holds out nothing (then the test split is empty).
    """
    indices = np.arange(count)
    if every <= 0:
        return indices, indices[:0]
    test = indices % every == 0
    return indices[~test], indices[test]


def images_have_alpha(paths) -> bool:
    """Whether any of the image files has an alpha channel or a transparent colour: a masked
    object (NeRF-synthetic) rather than an unbounded scene."""
    for path in paths:
        with Image.open(path) as image:
            if image.mode in ("RGBA", "LA", "PA") or "transparency" in image.info:
                return True
    return False


def load_image(path: Path, background: float, downscale: float = 1.0) -> np.ndarray:
    """[H, W, 3] float32 in [0, 1]; RGBA composited on a grey level `background`."""
    try:
        with Image.open(path) as image:
            image.load()
            if downscale != 1.0:
                size = (round(image.width / downscale), round(image.height / downscale))
                image = image.resize(size, Image.Resampling.BOX)
            pixels = np.asarray(image.convert("RGBA"), dtype=np.float32) / 255.0
    except OSError as err:
        raise InputError(f"cannot read image {path}: {err}") from None
    rgb, alpha = pixels[..., :3], pixels[..., 3:]
    return rgb * alpha + background * (1.0 - alpha)


def load_colmap(model_dir: Path, image_dir: Path, config: DataConfig = DataConfig()) -> Dataset:
    """A dataset from a COLMAP model (pinhole cameras) and the folder of its images."""
    model = read_model(model_dir)
    transform = normalize_scene(model.cameras, model.points)
    paths = [Path(image_dir) / name for name in model.names]
    missing = [p.name for p in paths if not p.exists()]
    if missing:
        raise InputError(f"the COLMAP model names images missing from {image_dir}: {missing[:5]}")
    points = transform.to_normalized(model.points) if len(model.points) else None
    return _assemble(model.names, paths, model.cameras, transform, config, points)


def load_transforms(
    path: Path, config: DataConfig = DataConfig(), points: np.ndarray | None = None
) -> Dataset:
    """A dataset from a NeRF `transforms.json` (RGBA composited on `config.background`).

    `points` [P, 3]: sparse surface points in the transforms' frame (SfM's, found for these
    cameras by the poses stage), which shape the normalisation as a COLMAP model's do."""
    frames = read_transforms(path)
    cameras = [frame.camera for frame in frames]
    paths = [frame.image_path for frame in frames]
    names = [str(p.relative_to(Path(path).parent.resolve())) for p in paths]
    if points is not None and not len(points):
        points = None
    transform = normalize_scene(cameras, points)
    normalized = None if points is None else transform.to_normalized(points)
    return _assemble(names, paths, cameras, transform, config, normalized)


def load_dataset(
    path: Path, config: DataConfig = DataConfig(), points: np.ndarray | None = None
) -> Dataset:
    """Find and load a dataset: a transforms.json, a COLMAP model folder, or a poses output.

    `points` go with a transforms.json (`load_transforms`); a COLMAP model has its own.

    Looks for, in order: `path` itself as a `transforms*.json`; `path/transforms.json` (or
    `transforms_train.json`); `path/sparse` (or `sparse/0`) with `path/images`; `path` as a
    model folder with `../images`.
    """
    path = Path(path)
    if path.is_file() and path.suffix == ".json":
        return load_transforms(path, config, points)
    for name in ("transforms.json", "transforms_train.json"):
        if (path / name).exists():
            return load_transforms(path / name, config, points)
    for model_dir in (path / "sparse", path / "sparse" / "0"):
        if is_model_dir(model_dir) and (path / "images").is_dir():
            return load_colmap(model_dir, path / "images", config)
    if is_model_dir(path) and (path.parent / "images").is_dir():
        return load_colmap(path, path.parent / "images", config)
    if path.is_dir():
        raise InputError(
            f"{path} has no camera poses (no transforms.json or COLMAP sparse model); "
            f"for a folder of photos, run `kiln poses {path} --out DIR` and load DIR"
        )
    raise InputError(f"{path} does not exist")


def _assemble(
    names: list[str],
    paths: list[Path],
    cameras: list[Camera],
    transform: SceneTransform,
    config: DataConfig,
    points: np.ndarray | None,
) -> Dataset:
    background = _BACKGROUNDS[config.background]
    images = [load_image(p, background, config.downscale) for p in paths]
    cameras = [
        transform.apply_to_camera(c).resized(image.shape[1], image.shape[0])
        for c, image in zip(cameras, images, strict=True)
    ]
    train, test = holdout_split(len(names), config.holdout_every)
    return Dataset(names, images, cameras, train, test, transform, points)

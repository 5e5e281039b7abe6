"""The ingest stage: validate uploaded photos and normalise them for the poses stage.

Each photo is decoded (never trusted by its extension), turned upright by its EXIF orientation,
converted to RGB (an alpha channel is composited on white), downscaled so its longest side is at
most `max_image_size`, and written as a quality-95 JPEG without EXIF, so every later stage reads
the pixels the same way COLMAP does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from PIL import Image, ImageOps, UnidentifiedImageError

from pipeline.config import IngestConfig
from pipeline.errors import InputError

# Decompression-bomb guard: a photo above this many pixels is refused, not decoded.
MAX_PIXELS = 200_000_000
Image.MAX_IMAGE_PIXELS = MAX_PIXELS

ProgressFn = Callable[[int, int], None]


@dataclass(frozen=True)
class IngestReport:
    """What ingest kept and why it refused the rest (name -> reason)."""

    kept: list[str]
    refused: dict[str, str] = field(default_factory=dict)
    resized: int = 0


def list_photos(folder: Path) -> list[Path]:
    """The regular files of a folder, sorted by name; hidden files are ignored."""
    folder = Path(folder)
    if not folder.is_dir():
        raise InputError(f"{folder} is not a folder of photos")
    return sorted(p for p in folder.iterdir() if p.is_file() and not p.name.startswith("."))


def ingest_photos(
    source: Path, dest: Path, config: IngestConfig, progress: ProgressFn | None = None
) -> IngestReport:
    """Validate every file of `source` and write normalised JPEGs to `dest`.

    Raises InputError when the folder is empty, when any file is not a readable photo (all of
    them are named), or when fewer than `config.min_images` remain.
    """
    files = list_photos(source)
    if not files:
        raise InputError(f"no photos in {source}: the folder is empty")
    _check_unique_stems(files)
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    kept, refused, resized = [], {}, 0
    for done, path in enumerate(files, start=1):
        try:
            image = read_photo(path)
        except InputError as err:
            refused[path.name] = str(err)
        else:
            resized += _write_normalised(image, dest / f"{path.stem}.jpg", config.max_image_size)
            kept.append(f"{path.stem}.jpg")
        if progress:
            progress(done, len(files))
    _check_outcome(files, kept, refused, config)
    return IngestReport(kept, refused, resized)


def read_photo(path: Path) -> Image.Image:
    """Decode a photo fully, upright, as RGB; InputError naming the file if it is not one."""
    try:
        with Image.open(path) as image:
            image.load()  # decode every pixel now: truncated files fail here, not later
            upright = ImageOps.exif_transpose(image)
            rgb = _to_rgb(upright)
            rgb.info["exif"] = upright.getexif().tobytes()
            return rgb
    except Image.DecompressionBombError:
        raise InputError(f"{path.name}: larger than {MAX_PIXELS:,} pixels") from None
    except UnidentifiedImageError:
        raise InputError(f"{path.name}: not an image file (unrecognised format)") from None
    except (OSError, SyntaxError, ValueError) as err:
        raise InputError(f"{path.name}: corrupt or truncated image ({err})") from None


def _to_rgb(image: Image.Image) -> Image.Image:
    if image.mode in ("RGBA", "LA", "PA") or (image.mode == "P" and "transparency" in image.info):
        rgba = image.convert("RGBA")
        white = Image.new("RGBA", rgba.size, (255, 255, 255, 255))
        return Image.alpha_composite(white, rgba).convert("RGB")
    return image.convert("RGB")


def _write_normalised(image: Image.Image, path: Path, max_size: int) -> bool:
    """Write as JPEG, downscaled to `max_size`; True if it was downscaled.

    The camera's EXIF tags (make, model, focal length) are kept: COLMAP uses them to group
    photos by camera and for its first focal-length guess. The orientation tag is not, as the
    pixels are already upright.
    """
    exif = _camera_exif(image)
    scale = max_size / max(image.size)
    if scale < 1.0:
        size = (max(1, round(image.width * scale)), max(1, round(image.height * scale)))
        image = image.resize(size, Image.Resampling.LANCZOS)
    image.save(path, "JPEG", quality=95, exif=exif)
    return scale < 1.0


# EXIF tags worth keeping: Make, Model (IFD0); FocalLength, FocalLengthIn35mmFilm (Exif IFD).
_IFD0_TAGS = (0x010F, 0x0110)
_EXIF_IFD = 0x8769
_EXIF_TAGS = (0x920A, 0xA405)


def _camera_exif(image: Image.Image) -> Image.Exif:
    source = image.getexif()
    exif = Image.Exif()
    for tag in _IFD0_TAGS:
        if tag in source:
            exif[tag] = source[tag]
    inner = source.get_ifd(_EXIF_IFD)
    kept = {tag: inner[tag] for tag in _EXIF_TAGS if tag in inner}
    if kept:
        exif.get_ifd(_EXIF_IFD).update(kept)
    return exif


def _check_unique_stems(files: list[Path]) -> None:
    seen: dict[str, str] = {}
    for path in files:
        if path.stem in seen:
            raise InputError(
                f"{seen[path.stem]} and {path.name} share a name apart from the extension; "
                "rename one"
            )
        seen[path.stem] = path.name


def _check_outcome(files: list[Path], kept: list[str], refused: dict, config: IngestConfig) -> None:
    if refused:
        listed = "; ".join(refused.values())
        raise InputError(
            f"{len(refused)} of {len(files)} files are not readable photos: {listed}. "
            "Remove or replace them and try again"
        )
    if len(kept) < config.min_images:
        raise InputError(
            f"only {len(kept)} photo(s); at least {config.min_images} overlapping photos of the "
            "scene are needed (dozens are better)"
        )

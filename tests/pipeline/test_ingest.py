"""Ingest: photos are decoded, turned upright, made RGB and bounded in size; bad files named."""

import numpy as np
import pytest
from PIL import Image

from pipeline.config import IngestConfig
from pipeline.errors import InputError
from pipeline.ingest import ingest_photos


def write_photo(path, size=(64, 48), mode="RGB", seed=0):
    rng = np.random.default_rng(seed)
    channels = {"RGB": 3, "RGBA": 4}[mode]
    pixels = rng.integers(0, 255, size=(size[1], size[0], channels), dtype=np.uint8)
    Image.fromarray(pixels, mode).save(path)


def test_photos_become_bounded_rgb_jpegs(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    write_photo(src / "a.png", size=(400, 200))
    write_photo(src / "b.png", size=(50, 40), mode="RGBA")
    write_photo(src / "c.jpg", size=(120, 90))
    report = ingest_photos(src, tmp_path / "out", IngestConfig(max_image_size=100))
    assert report.kept == ["a.jpg", "b.jpg", "c.jpg"] and report.resized == 2
    with Image.open(tmp_path / "out" / "a.jpg") as im:
        assert im.size == (100, 50) and im.mode == "RGB"


def test_exif_orientation_is_applied(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    image = Image.new("RGB", (80, 40), "red")
    exif = Image.Exif()
    exif[0x0112] = 6  # rotate 90 degrees clockwise to display
    exif[0x010F], exif[0x0110] = "Kiln", "Camera 1"
    exif.get_ifd(0x8769)[0x920A] = 4.25  # focal length, mm
    image.save(src / "rotated.jpg", exif=exif)
    for name in ("x.jpg", "y.jpg"):
        write_photo(src / name)
    ingest_photos(src, tmp_path / "out", IngestConfig())
    with Image.open(tmp_path / "out" / "rotated.jpg") as im:
        assert im.size == (40, 80)
        kept = im.getexif()
        assert 0x0112 not in kept  # upright now: no orientation left to apply
        assert (kept[0x010F], kept[0x0110]) == ("Kiln", "Camera 1")  # COLMAP groups by these
        assert float(kept.get_ifd(0x8769)[0x920A]) == 4.25


def test_every_bad_file_is_named(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in range(3):
        write_photo(src / f"good{k}.jpg", seed=k)
    (src / "notes.jpg").write_text("this is a text file, not a photo")
    write_photo(src / "cut.jpg", size=(200, 200))
    data = (src / "cut.jpg").read_bytes()
    (src / "cut.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError) as err:
        ingest_photos(src, tmp_path / "out", IngestConfig())
    message = str(err.value)
    assert "notes.jpg: not an image file" in message
    assert "cut.jpg: corrupt or truncated" in message
    assert "2 of 5 files" in message


def test_too_few_and_empty(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    with pytest.raises(InputError, match="empty"):
        ingest_photos(src, tmp_path / "out", IngestConfig())
    write_photo(src / "a.jpg")
    write_photo(src / "b.jpg")
    with pytest.raises(InputError, match="only 2 photo"):
        ingest_photos(src, tmp_path / "out", IngestConfig())


def test_names_that_would_collide_are_refused(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for name in ("a.jpg", "a.png", "b.jpg"):
        write_photo(src / name)
    with pytest.raises(InputError, match="share a name"):
        ingest_photos(src, tmp_path / "out", IngestConfig())

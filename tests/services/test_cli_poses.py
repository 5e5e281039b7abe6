"""`kiln poses` end to end: bad inputs get clear messages; the sample scene registers exactly."""

import json

import numpy as np
import pytest
from PIL import Image

from services.cli.main import main


def run_kiln(*argv):
    return main([str(a) for a in argv])


def write_noise_photos(folder, count, size=(320, 240)):
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    for k in range(count):
        pixels = rng.integers(0, 255, size=(size[1], size[0], 3), dtype=np.uint8)
        Image.fromarray(pixels).save(folder / f"noise_{k:02d}.jpg", quality=95)


def error_of(capsys, *argv) -> str:
    assert run_kiln(*argv) == 2
    return " ".join(capsys.readouterr().err.split())


@pytest.fixture()
def photos(tmp_path):
    folder = tmp_path / "photos"
    write_noise_photos(folder, 3, size=(64, 48))
    return folder


def test_text_file_renamed_jpg(photos, tmp_path, capsys):
    (photos / "holiday.jpg").write_text("definitely not a JPEG")
    message = error_of(capsys, "poses", photos, "--out", tmp_path / "out", "--json")
    assert "holiday.jpg: not an image file" in message


def test_truncated_jpeg(photos, tmp_path, capsys):
    data = (photos / "noise_00.jpg").read_bytes()
    (photos / "noise_00.jpg").write_bytes(data[: len(data) // 3])
    message = error_of(capsys, "poses", photos, "--out", tmp_path / "out", "--json")
    assert "noise_00.jpg: corrupt or truncated" in message


def test_two_photos(tmp_path, capsys):
    write_noise_photos(tmp_path / "two", 2, size=(64, 48))
    message = error_of(capsys, "poses", tmp_path / "two", "--out", tmp_path / "out", "--json")
    assert "only 2 photo(s)" in message and "at least 3" in message


def test_empty_folder(tmp_path, capsys):
    (tmp_path / "empty").mkdir()
    message = error_of(capsys, "poses", tmp_path / "empty", "--out", tmp_path / "out", "--json")
    assert "no photos" in message and "empty" in message


def test_missing_folder(tmp_path, capsys):
    message = error_of(capsys, "poses", tmp_path / "nope", "--out", tmp_path / "out", "--json")
    assert "not a folder of photos" in message


def test_random_noise_cannot_be_matched(tmp_path, capsys):
    write_noise_photos(tmp_path / "noise", 10)
    message = error_of(
        capsys, "poses", tmp_path / "noise", "--out", tmp_path / "out", "--json", "--threads", 2
    )
    assert "of 10 photos could be matched" in message and "overlap and texture" in message


def test_bad_override_names_the_key(photos, tmp_path, capsys):
    message = error_of(
        capsys, "poses", photos, "--out", tmp_path / "out", "--set", "poses.matcher=best"
    )
    assert "poses.matcher" in message and "exhaustive" in message


def test_every_command_explains_itself(capsys):
    with pytest.raises(SystemExit) as exit_info:
        run_kiln("--help")
    assert exit_info.value.code == 0
    top = capsys.readouterr().out
    for command in ("sample", "poses", "demo", "config"):
        assert command in top
        with pytest.raises(SystemExit):
            run_kiln(command, "--help")
        text = capsys.readouterr().out
        assert len(text.split()) > 30, command  # a description, not just a usage line


def test_sample_poses_match_ground_truth(tmp_path, capsys):
    """A smaller sample registers every photo, with sub-percent pose error after alignment."""
    sample = tmp_path / "sample"
    assert run_kiln("sample", "--out", sample, "--views", 24, "--size", "320x240", "--json") == 0
    capsys.readouterr()
    out = tmp_path / "poses"
    code = run_kiln(
        "poses",
        sample / "images",
        "--out",
        out,
        "--json",
        "--threads",
        2,
        "--ground-truth",
        sample / "transforms.json",
    )
    assert code == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["num_registered"] == 24 and summary["unregistered"] == []
    orbit_radius = json.loads((sample / "scene.json").read_text())["orbit_radius"]
    truth = summary["ground_truth"]
    assert truth["mean_centre_error"] < 0.005 * orbit_radius
    assert truth["mean_rotation_error_deg"] < 0.2
    assert (out / "sparse" / "cameras.bin").exists() and (out / "colmap.log").stat().st_size > 0
    assert json.loads((out / "poses.json").read_text())["num_registered"] == 24
    assert json.loads((out / "config.json").read_text())["preset"] == "standard"

"""`kiln reconstruct` on a real local Ray: a small NeRF dataset (transforms.json) at `tiny`.

The dataset and settings are the job driver test's, so the field's compilation is shared.
"""

import contextlib
import io
import json
import math

import numpy as np
import pytest
import ray
from PIL import Image

from services.cli.main import main
from services.cli.reconstruct import default_job_id
from tests.workers.test_job_driver import SETTINGS, start_local_ray, write_sphere_dataset

FAST = ["--preset", "tiny", *(arg for setting in SETTINGS for arg in ("--set", setting))]


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    start_local_ray()
    yield
    ray.shutdown()


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    return write_sphere_dataset(tmp_path_factory.mktemp("cli") / "sphere")


@pytest.fixture(scope="module")
def first_run(dataset, tmp_path_factory):
    out = tmp_path_factory.mktemp("out")
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["reconstruct", str(dataset), "--out", str(out), "--json", *FAST])
    return code, json.loads(stdout.getvalue().strip().splitlines()[-1]), out


def test_json_summary(first_run):
    code, summary, out = first_run
    assert code == 0 and summary["status"] == "succeeded" and summary["job_id"] == "sphere"
    stages = {row["stage"]: row["status"] for row in summary["timings"]["stages"]}
    assert set(stages.values()) == {"ran"} and summary["not_produced"] == []
    assert math.isfinite(summary["figures"]["field"]["heldout_psnr"])
    job = out / "jobs" / "sphere"
    assert summary["artifacts"] == str(job.resolve())
    assert (job / "report" / "timings.json").is_file() and (job / "field" / "params.npz").is_file()
    assert (job / "mesh" / "mesh.ply").is_file() and summary["figures"]["mesh"]["faces"] > 0
    assert (job / "export" / "scene.glb.gz").is_file()
    assert (job / "report" / "metrics.json").is_file()


def test_rerun_prints_the_time_table_from_cached_stages(first_run, dataset, capsys):
    _, _, out = first_run
    assert main(["reconstruct", str(dataset), "--out", str(out), *FAST]) == 0
    text = " ".join(capsys.readouterr().out.split())
    for expected in ("time per stage", "cached", "BOG h", "Table 10", "60.1", "held-out PSNR"):
        assert expected in text, expected
    assert "held-out quality" in text and "mesh, after 8-bit export" in text
    assert f"scene: {out.resolve() / 'jobs' / 'sphere' / 'export' / 'scene.glb.gz'}" in text


def test_two_photos_fail_naming_the_stage(tmp_path, capsys):
    photos = tmp_path / "two"
    photos.mkdir()
    for k in range(2):
        Image.fromarray(np.full((32, 32, 3), 40 * k, np.uint8)).save(photos / f"p{k}.jpg")
    assert main(["reconstruct", str(photos), "--out", str(tmp_path / "out"), "--json"]) == 2
    message = " ".join(capsys.readouterr().err.split())
    assert "stage ingest failed: only 2 photo(s)" in message


def test_help_lists_reconstruct(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    assert "reconstruct" in capsys.readouterr().out


def test_default_job_id(tmp_path):
    assert default_job_id(tmp_path / "My Photos!") == "My-Photos"
    assert default_job_id(tmp_path / "garden" / "images") == "garden"

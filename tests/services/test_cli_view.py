"""`kiln view`: a real process serving a scene on 127.0.0.1, opened in headless Chromium."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from pipeline.errors import InputError
from pipeline.gltf_export import encode_glb
from pipeline.sample_asset import sample_asset
from services.cli.view import find_scene
from workers.headless_chromium import Chromium


@pytest.fixture(scope="module")
def glb(tmp_path_factory):
    path = tmp_path_factory.mktemp("scene") / "scene.glb"
    path.write_bytes(encode_glb(sample_asset(views=2, width=160, height=120)))
    return path


def test_kiln_view_serves_a_bare_glb_to_the_browser(glb, chromium_executable):
    command = [sys.executable, "-m", "services.cli.main", "view", str(glb), "--port", "0"]
    command += ["--camera", "orbit_001"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, env=os.environ.copy())
    try:
        line = process.stdout.readline().strip()
        assert line.startswith("viewer: http://127.0.0.1:"), line
        url = line.removeprefix("viewer: ")
        with Chromium(320, 240, chromium_executable) as browser:
            page = browser.open(url)
            faces = page.evaluate("kiln.ready.then(() => kiln.faces)")
            camera = page.evaluate("kiln.cameraName")
        assert faces == 33320 and camera == "orbit_001"
    finally:
        process.terminate()
        process.wait(timeout=10)


def test_find_scene_takes_a_job_or_export_folder_and_refuses_others(tmp_path, glb):
    export = tmp_path / "job" / "export"
    export.mkdir(parents=True)
    (export / "scene.glb.gz").write_bytes(b"\x1f\x8b")
    assert find_scene(tmp_path / "job") == export / "scene.glb.gz"
    assert find_scene(export) == export / "scene.glb.gz"
    assert find_scene(glb) == glb
    with pytest.raises(InputError, match="no scene at"):
        find_scene(tmp_path / "nothing")
    with pytest.raises(InputError, match="no scene at"):
        find_scene(tmp_path)

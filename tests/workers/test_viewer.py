"""The web viewer in real headless Chromium against the Python reference renderer.

The scene is the bundled sample's ground-truth mesh with per-vertex 8-bit spherical Gaussians
(pipeline/sample_asset.py), exported and read back as the viewer reads it. Screenshots of every
comparison go to the shots folder (tests/conftest.py). Model B (triplane + voxel textures) is
in test_viewer_textures.py.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from pipeline.cameras import Camera
from pipeline.gltf_export import decode_glb, encode_glb, gzip_bytes
from pipeline.image_metrics import psnr
from pipeline.rasteriser import rasterise_views
from pipeline.reference_renderer import render_supersampled, render_views
from pipeline.sample_asset import sample_asset
from workers.headless_chromium import BrowserError, Chromium
from workers.viewer_driver import ViewerPage, serve_folder, write_export_folder

WIDTH, HEIGHT = 400, 300


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    asset = sample_asset(subdivisions=1, views=4, width=WIDTH, height=HEIGHT)
    glb = encode_glb(asset)
    folder = write_export_folder(tmp_path_factory.mktemp("export"), gzip_bytes(glb))
    cameras = [Camera.from_dict(c) for c in asset.extras["cameras"]]
    return decode_glb(glb), cameras, folder


@pytest.fixture(scope="module")
def viewer(scene, chromium_executable):
    _, _, folder = scene
    with serve_folder(folder) as url, Chromium(WIDTH, HEIGHT, chromium_executable) as browser:
        yield ViewerPage(browser, url)


def as_float(image: np.ndarray) -> np.ndarray:
    return image.astype(np.float32) / 255.0


def save(shots_dir, name: str, image: np.ndarray) -> None:
    if image.dtype != np.uint8:
        image = np.round(np.clip(image, 0.0, 1.0) * 255.0).astype(np.uint8)
    Image.fromarray(image).save(shots_dir / f"viewer_{name}.png")


def orbit(camera: Camera, degrees: float) -> Camera:
    """The camera turned about the world z axis (the sample's up) through the origin."""
    a = np.radians(degrees)
    rotation = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0, 0, 1]])
    return camera.with_pose(rotation @ camera.c2w)


@pytest.mark.parametrize("view", [0, 2])
def test_viewer_draws_what_the_reference_renderer_draws(scene, viewer, view, shots_dir):
    asset, cameras, _ = scene
    camera = cameras[view]
    viewer.set(camera=camera, aa="off", mode="full")
    drawn = viewer.render(1)
    reference = next(render_views(asset, [camera]))
    save(shots_dir, f"noaa_{view}", drawn)
    save(shots_dir, f"reference_{view}", reference)
    assert drawn.shape == (HEIGHT, WIDTH, 3)
    assert psnr(as_float(drawn), reference) >= 35.0
    # Not a blank or uniform frame: the scene covers most of it, with texture.
    clear = asset.clear.astype(np.float32) / 255
    assert np.mean(np.abs(as_float(drawn) - clear).max(axis=-1) > 0.02) > 0.4


def test_taa_converges_to_the_supersampled_reference_when_still(scene, viewer, shots_dir):
    asset, cameras, _ = scene
    camera = cameras[1]
    supersampled = render_supersampled(asset, camera, subrays=16)
    viewer.set(camera=camera, aa="off")
    no_aa = viewer.render(1)
    viewer.set(aa="taa")
    viewer.reset_history()
    still = viewer.render(16)
    save(shots_dir, "taa_still", still)
    save(shots_dir, "reference_16x", supersampled)
    converged = psnr(as_float(still), supersampled)
    aliased = psnr(as_float(no_aa), supersampled)
    # 16 jittered frames are the 16 sub-pixel samples: the same picture up to 8-bit rounding.
    assert converged >= 45.0, (converged, aliased)
    assert converged > aliased + 5.0
    # ...and that is what stays on screen while the camera does not move.
    assert psnr(as_float(viewer.render(16)), supersampled) >= 45.0


def test_taa_beats_no_aa_under_a_slow_camera_move(scene, viewer, shots_dir):
    asset, cameras, _ = scene
    final = cameras[3]
    supersampled = render_supersampled(asset, final, subrays=16)
    viewer.set(camera=final, aa="off")
    no_aa = viewer.render(1)
    viewer.set(aa="taa")
    viewer.reset_history()
    for k in range(-23, 1):  # 0.1 degrees a frame, about 3 pixels at the scene's centre
        viewer.set(camera=orbit(final, 0.1 * k))
        moving = viewer.render(1)
    save(shots_dir, "taa_moving", moving)
    assert psnr(as_float(moving), supersampled) > psnr(as_float(no_aa), supersampled) + 0.5


def test_debug_modes_split_the_colour(scene, viewer):
    """Diffuse only plus view-dependent only is the full colour wherever nothing clips."""
    _, cameras, _ = scene
    viewer.set(camera=cameras[0], aa="off")
    parts = {}
    for mode in ("full", "diffuse", "specular", "normals"):
        viewer.set(mode=mode)
        parts[mode] = viewer.render(1).astype(np.int32)
    viewer.set(mode="full")
    asset = scene[0]
    covered = next(rasterise_views(asset.vertices, asset.faces, [cameras[0]])).covered
    unclipped = covered & (parts["full"].max(axis=-1) < 250)
    total = parts["diffuse"] + parts["specular"]
    mismatched = np.abs(total - parts["full"]).max(axis=-1) > 2
    # Up to rounding, except at a few silhouette pixels where coverage differs from Embree's.
    assert mismatched[unclipped].mean() < 0.002
    assert parts["specular"][covered].mean() > 1.0  # the lobes are there
    assert np.abs(parts["normals"] - parts["full"]).mean() > 10  # a different picture


def test_viewer_jumps_to_a_training_camera_by_name(scene, viewer):
    asset, cameras, _ = scene
    viewer.page.evaluate("kiln.setCamera(2)")
    by_index = viewer.render(1)
    viewer.set(camera=cameras[2])
    assert np.array_equal(by_index, viewer.render(1))
    names = viewer.page.evaluate("kiln.scene.cameras.map(c => c.name)")
    assert names == [f"orbit_{k:03d}" for k in range(4)]


def plain_gltf(kiln: dict | None = None) -> bytes:
    """A valid GLB with `kiln` as its asset.extras.kiln; by default none: one Kiln did not
    write."""
    asset = {"version": "2.0", **({"extras": {"kiln": kiln}} if kiln else {})}
    document = json.dumps({"asset": asset, "scenes": [{"nodes": []}]}).encode()
    document += b" " * (-len(document) % 4)
    chunk = len(document).to_bytes(4, "little") + b"JSON" + document
    return b"glTF" + (2).to_bytes(4, "little") + (12 + len(chunk)).to_bytes(4, "little") + chunk


@pytest.mark.parametrize(
    "name, payload, message",
    [
        ("nothing.glb.gz", None, "HTTP 404"),
        ("garbage.glb", b"this is not a scene" * 10, "not a GLB"),
        ("plain.glb", plain_gltf(), "was not written by Kiln"),
        ("unknown.glb", plain_gltf({"format": "nerf-mlp"}), '"nerf-mlp" is not one this viewer'),
    ],
    ids=["missing", "garbage", "not-kiln", "unknown-format"],
)
def test_a_scene_it_cannot_draw_is_an_error_on_the_page(
    scene, chromium_executable, shots_dir, name, payload, message
):
    _, _, folder = scene
    if payload is not None:
        (folder / name).write_bytes(payload)
    with serve_folder(folder) as url, Chromium(WIDTH, HEIGHT, chromium_executable) as browser:
        page = browser.open(f"{url}/viewer/index.html?scene=../{name}&loop=0")
        with pytest.raises(BrowserError, match=message):
            page.evaluate("kiln.ready")
        text = page.evaluate("document.getElementById('message').textContent")
        page.screenshot(shots_dir / f"viewer_error_{name.split('.')[0]}.png")
    assert text.startswith("Could not show the scene") and message in text
    assert "<" not in text  # no error page's HTML in the message


def test_the_interactive_page_renders_and_reports_frame_time(scene, chromium_executable, shots_dir):
    _, _, folder = scene
    with serve_folder(folder) as url, Chromium(960, 540, chromium_executable) as browser:
        page = browser.open(f"{url}/viewer/index.html?camera=orbit_001")
        page.evaluate("kiln.ready.then(() => true)")
        hud = page.wait_for(
            "/ms\\/frame/.test(document.getElementById('hud').textContent) && "
            "document.getElementById('hud').textContent"
        )
        page.screenshot(shots_dir / "viewer_interactive.png")
    assert "TAA" in hud and "faces" in hud and "orbit_001" in hud and "model A" in hud
    assert "MB on the GPU" in hud


def test_mouse_and_keys_move_the_camera_and_switch_modes(scene, chromium_executable):
    _, _, folder = scene
    with serve_folder(folder) as url, Chromium(640, 480, chromium_executable) as browser:
        page = browser.open(f"{url}/viewer/index.html?camera=0")
        page.evaluate("kiln.ready.then(() => true)")
        pose = "JSON.stringify(kiln.controls.c2w())"
        start = page.evaluate(pose)
        page.drag((320, 240), (420, 260))
        page.wait_for(f"{pose} !== {json.dumps(start)}")
        assert page.evaluate("kiln.controls.fixed === null")  # the user took over
        page.press("]")
        assert page.evaluate("kiln.cameraIndex") == 1
        assert page.evaluate("kiln.controls.c2w() === kiln.scene.cameras[1].c2w")
        page.press("3")
        assert page.evaluate("kiln.options.mode") == "specular"
        page.press("t")
        assert page.evaluate("kiln.options.aa") == "off"
        before = page.evaluate(pose)
        page.press("f")  # fly: turning keeps the eye where it is
        assert page.evaluate("kiln.controls.fly") is True
        page.drag((320, 240), (300, 240))
        page.wait_for(f"{pose} !== {json.dumps(before)}")
        eye_before = np.array(json.loads(before))[:, 3]
        eye_after = np.array(json.loads(page.evaluate(pose)))[:, 3]
        np.testing.assert_allclose(eye_after, eye_before, atol=1e-6)


def test_a_pinch_zooms_in(scene, chromium_executable):
    _, _, folder = scene
    with serve_folder(folder) as url, Chromium(640, 480, chromium_executable) as browser:
        page = browser.open(f"{url}/viewer/index.html?camera=0")
        page.evaluate("kiln.ready.then(() => true)")
        before = page.evaluate("kiln.controls.distance")
        page.pinch((320, 240), 100, 300)
        after = page.wait_for(f"kiln.controls.distance < {before} && kiln.controls.distance")
    assert after < 0.6 * before

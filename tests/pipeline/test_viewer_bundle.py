"""The viewer bundle is one self-contained page; the sample asset and the supersampled
reference it is tested against keep their promises."""

from __future__ import annotations

import re

import numpy as np
import pytest

from pipeline.cameras import Camera, look_at
from pipeline.gltf_export import decode_glb, encode_glb
from pipeline.reference_renderer import render_supersampled, render_views
from pipeline.sample_asset import sample_asset
from pipeline.spherical_gaussians import near_faces
from pipeline.viewer_bundle import SOURCE_DIR, viewer_html, write_viewer


def test_the_bundle_inlines_every_script_and_fetches_nothing_else():
    page = viewer_html()
    assert "<script src" not in page
    for script in re.findall(r'<script src="([\w.-]+)"', (SOURCE_DIR / "index.html").read_text()):
        assert (SOURCE_DIR / script).read_text() in page
    # No CDN, no font or stylesheet from elsewhere: the only URL it loads is ?scene=.
    assert not re.search(r"(https?:)?//[\w.-]+\.(com|org|net|io)", page)
    assert "../scene.glb.gz" in page


def test_write_viewer(tmp_path):
    path = write_viewer(tmp_path / "viewer")
    assert path == tmp_path / "viewer" / "index.html"
    assert path.read_text(encoding="utf-8") == viewer_html()


def test_camera_dict_round_trip():
    camera = Camera(
        500.0, 510.0, 320.5, 240.25, 640, 480, look_at(np.array([3.0, 1, 2]), np.zeros(3))
    )
    data = camera.to_dict("view_07")
    assert data["name"] == "view_07" and len(data["c2w"]) == 3 and len(data["c2w"][0]) == 4
    back = Camera.from_dict(data)
    assert (back.fx, back.fy, back.cx, back.cy, back.width, back.height) == (
        500.0,
        510.0,
        320.5,
        240.25,
        640,
        480,
    )
    np.testing.assert_array_equal(back.c2w, camera.c2w)


@pytest.fixture(scope="module")
def asset():
    return sample_asset(views=3, width=96, height=72)


def test_sample_asset_is_deterministic_and_exports(asset):
    again = sample_asset(views=3, width=96, height=72)
    for key, value in asset.codes.items():
        np.testing.assert_array_equal(value, again.codes[key])
    np.testing.assert_array_equal(asset.near, near_faces(asset.vertices, asset.faces))
    assert 0.1 < asset.near.mean() < 0.9  # both primitives are exercised
    assert [c["name"] for c in asset.extras["cameras"]] == ["orbit_000", "orbit_001", "orbit_002"]
    back = decode_glb(encode_glb(asset))
    assert back.extras["cameras"] == asset.extras["cameras"]
    # Every code varies across vertices.
    for key, value in asset.codes.items():
        assert value.reshape(len(value), -1).std(axis=0).min() > 1.0, key


def test_subdivision_keeps_the_surface(asset):
    finer = sample_asset(subdivisions=1, views=1, width=96, height=72)
    assert len(finer.faces) == 4 * len(asset.faces)
    # Subdivided vertices lie on the original faces: the first V are the original vertices.
    np.testing.assert_allclose(finer.vertices[: len(asset.vertices)], asset.vertices)


def test_supersampled_reference_is_the_mean_of_shifted_pixel_centres(asset):
    camera = Camera.from_dict(asset.extras["cameras"][0])
    single = render_supersampled(asset, camera, subrays=1)
    np.testing.assert_allclose(single, next(render_views(asset, [camera])), atol=1e-6)
    four = render_supersampled(asset, camera, subrays=4)
    # Brute force: the four sub-pixel positions (i + 0.25 | 0.75) as four cameras.
    shifted = [
        Camera(
            camera.fx,
            camera.fy,
            camera.cx + 0.5 - du,
            camera.cy + 0.5 - dv,
            camera.width,
            camera.height,
            camera.c2w,
        )
        for dv in (0.25, 0.75)
        for du in (0.25, 0.75)
    ]
    brute = np.mean(list(render_views(asset, shifted)), axis=0)
    np.testing.assert_allclose(four, brute, atol=1e-5)
    # Supersampling softens edges: it differs from the single sample mostly at silhouettes.
    assert 0 < np.abs(four - single).mean() < 0.05

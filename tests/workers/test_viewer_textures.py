"""The web viewer's model B ("bog-triplane-sg": triplane + voxel textures) in real headless
Chromium against the Python reference renderer (pipeline/reference_renderer.shade_textures).

The scene is the bundled sample's mesh and cameras with seeded random textures in every channel
of the planes and the voxels (pipeline/sample_asset.sample_textured_asset), at resolutions
where a texel covers several pixels, exported and read back as the viewer reads it. Some texels
have alpha 0 beside non-zero colour, which a decoder that premultiplies would lose. Screenshots
go to the shots folder as `viewer_textured_*.png`.
"""

from __future__ import annotations

import base64
import io
import json
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from pipeline.cameras import Camera
from pipeline.gltf_export import decode_glb, encode_glb, gzip_bytes
from pipeline.image_metrics import psnr
from pipeline.rasteriser import rasterise_views
from pipeline.reference_renderer import render_supersampled, render_views
from pipeline.sample_asset import sample_textured_asset
from pipeline.volume_textures import GROUPS
from tests.workers.test_viewer import as_float, orbit, save
from workers.headless_chromium import BrowserError, Chromium
from workers.viewer_driver import ViewerPage, serve_folder, write_export_folder

WIDTH, HEIGHT = 320, 240
TRIPLANE, VOXELS = 64, 16

# window.readLayers(texture, size, layers): a 2D-array or 3D RGBA8 texture's layers read back
# through a framebuffer, base64, layer after layer, texel rows j = 0 first.
READ_LAYERS = """
window.readLayers = (texture, size, layers) => {
  const gl = kiln.gl;
  const framebuffer = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
  const layer = size * size * 4;
  const out = new Uint8Array(layer * layers);
  for (let k = 0; k < layers; k++) {
    gl.framebufferTextureLayer(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, texture, 0, k);
    const part = out.subarray(k * layer, (k + 1) * layer);
    gl.readPixels(0, 0, size, size, gl.RGBA, gl.UNSIGNED_BYTE, part);
  }
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  gl.deleteFramebuffer(framebuffer);
  let binary = "";
  for (let i = 0; i < out.length; i += 0x8000) {
    binary += String.fromCharCode.apply(null, out.subarray(i, i + 0x8000));
  }
  return btoa(binary);
};
window.bytesOf = (b64) => Uint8Array.from(atob(b64), (c) => c.charCodeAt(0));
true
"""


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    textured = sample_textured_asset(
        views=4, width=WIDTH, height=HEIGHT, triplane_resolution=TRIPLANE, voxel_resolution=VOXELS
    )
    # Alpha 0 (and 1) under non-zero colour in a few texels of a plane and of the voxels.
    textured.planes[0, 10:14, 20:24, 3] = 0
    textured.planes[2, 30:32, 5:9, 7] = 1
    textured.voxels[3:5, 6:8, 8:10, 11] = 0
    glb = encode_glb(textured)
    folder = write_export_folder(tmp_path_factory.mktemp("export"), gzip_bytes(glb))
    cameras = [Camera.from_dict(c) for c in textured.extras["cameras"]]
    return decode_glb(glb), cameras, folder


@pytest.fixture(scope="module")
def viewer(scene, chromium_executable):
    _, _, folder = scene
    with serve_folder(folder) as url, Chromium(WIDTH, HEIGHT, chromium_executable) as browser:
        page = ViewerPage(browser, url)
        page.page.evaluate(READ_LAYERS)
        yield page


def read_layers(viewer: ViewerPage, texture: str, size: int, layers: int) -> np.ndarray:
    """[layers, size, size, 4] uint8 of the texture the JavaScript expression `texture` names."""
    data = viewer.page.evaluate(f"readLayers({texture}, {size}, {layers})")
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(layers, size, size, 4)


def test_the_textures_reach_the_gpu_byte_for_byte(scene, viewer):
    asset, _, _ = scene
    for table in (asset.planes, asset.voxels):
        alpha = table.reshape(-1, GROUPS, 4)[..., 3]
        assert (alpha == 0).any()  # the case a premultiplying decoder gets wrong
    for k in range(3):
        layers = read_layers(viewer, f"kiln.textures.planes[{k}]", TRIPLANE, GROUPS)
        want = np.moveaxis(asset.planes[k].reshape(TRIPLANE, TRIPLANE, GROUPS, 4), 2, 0)
        np.testing.assert_array_equal(layers, want, err_msg=f"plane {k}")
    for g in range(GROUPS):
        slices = read_layers(viewer, f"kiln.textures.voxels[{g}]", VOXELS, VOXELS)
        np.testing.assert_array_equal(slices, asset.voxels[..., 4 * g : 4 * g + 4], f"group {g}")


def png_with_every_filter(pixels: np.ndarray) -> bytes:
    """An 8-bit RGBA PNG of `pixels` [H, W, 4] whose row y uses filter type y % 5, its image
    data split over three IDAT chunks."""
    height, width, _ = pixels.shape
    rows = pixels.reshape(height, width * 4).astype(np.int32)
    lines, previous = [], np.zeros(width * 4, np.int32)
    for y, row in enumerate(rows):
        a = np.concatenate([np.zeros(4, np.int32), row[:-4]])
        b = previous
        c = np.concatenate([np.zeros(4, np.int32), previous[:-4]])
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        kind = y % 5
        predicted = [np.zeros_like(row), a, b, (a + b) // 2, paeth][kind]
        lines.append(bytes([kind]) + ((row - predicted) % 256).astype(np.uint8).tobytes())
        previous = row
    data = zlib.compress(b"".join(lines))
    third = len(data) // 3

    def chunk(kind: bytes, body: bytes) -> bytes:
        crc = struct.pack(">I", zlib.crc32(kind + body))
        return struct.pack(">I", len(body)) + kind + body + crc

    header = struct.pack(">IIBBBBB", width, height, 8, 6, 0, 0, 0)
    parts = [data[:third], data[third : 2 * third], data[2 * third :]]
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + b"".join(chunk(b"IDAT", part) for part in parts)
        + chunk(b"IEND", b"")
    )


def decode_in_browser(viewer: ViewerPage, png: bytes) -> np.ndarray:
    script = (
        f"Kiln.textures.decodePng(bytesOf({json.dumps(base64.b64encode(png).decode())}))"
        ".then((image) => { let s = ''; for (let i = 0; i < image.pixels.length; i += 0x8000)"
        " s += String.fromCharCode.apply(null, image.pixels.subarray(i, i + 0x8000));"
        " return [image.width, image.height, btoa(s)]; })"
    )
    width, height, data = viewer.page.evaluate(script)
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(height, width, 4)


def test_png_decoding_undoes_every_filter_type(viewer):
    rng = np.random.default_rng(3)
    noise = rng.integers(0, 256, (23, 17, 4), dtype=np.uint8)
    smooth = np.add.outer(np.arange(23), np.arange(17))[..., None] * [3, 5, 7, 11] % 256
    for pixels in (noise, smooth.astype(np.uint8)):
        decoded = decode_in_browser(viewer, png_with_every_filter(pixels))
        np.testing.assert_array_equal(decoded, pixels)
    # ...and Pillow's own choice of filters, as the exporter writes them.
    out = io.BytesIO()
    Image.fromarray(noise).save(out, format="PNG")
    np.testing.assert_array_equal(decode_in_browser(viewer, out.getvalue()), noise)
    out = io.BytesIO()
    Image.fromarray(noise[..., :3]).save(out, format="PNG")
    with pytest.raises(BrowserError, match="not 8-bit RGBA"):
        decode_in_browser(viewer, out.getvalue())


@pytest.mark.parametrize("target", ["TEXTURE_3D", "TEXTURE_2D_ARRAY"])
def test_an_atlas_of_several_columns_uploads_tile_by_tile(viewer, target):
    """Tile k at column k // rows, row k % rows (what files get above 16384 pixels a column),
    the last column part empty."""
    size, tiles, rows = 4, 10, 3
    columns = -(-tiles // rows)
    rng = np.random.default_rng(4)
    tile_pixels = rng.integers(0, 256, (tiles, size, size, 4), dtype=np.uint8)
    atlas = np.zeros((rows * size, columns * size, 4), np.uint8)
    for k in range(tiles):
        column, row = divmod(k, rows)
        atlas[row * size : (row + 1) * size, column * size : (column + 1) * size] = tile_pixels[k]
    manifest = {
        "tile": size,
        "tiles": tiles,
        "rows": rows,
        "columns": columns,
        "width": columns * size,
        "height": rows * size,
    }
    png = base64.b64encode(png_with_every_filter(atlas)).decode()
    viewer.page.evaluate(
        f"Kiln.textures.decodePng(bytesOf({json.dumps(png)})).then((image) => {{"
        f" window.atlasTexture = Kiln.textures.atlasTexture(kiln.gl, kiln.gl.{target}, image,"
        f" {json.dumps(manifest)}); return true; }})"
    )
    np.testing.assert_array_equal(read_layers(viewer, "atlasTexture", size, tiles), tile_pixels)
    viewer.page.evaluate("kiln.gl.deleteTexture(atlasTexture), true")


@pytest.mark.parametrize("view", [0, 2])
def test_viewer_draws_model_b_as_the_reference_renderer_does(scene, viewer, view, shots_dir):
    asset, cameras, _ = scene
    camera = cameras[view]
    viewer.set(camera=camera, aa="off", mode="full")
    drawn = viewer.render(1)
    reference = next(render_views(asset, [camera]))
    save(shots_dir, f"textured_noaa_{view}", drawn)
    save(shots_dir, f"textured_reference_{view}", reference)
    assert drawn.shape == (HEIGHT, WIDTH, 3)
    assert psnr(as_float(drawn), reference) >= 40.0
    clear = asset.clear.astype(np.float32) / 255
    assert np.mean(np.abs(as_float(drawn) - clear).max(axis=-1) > 0.02) > 0.4


def test_model_b_taa_converges_to_the_supersampled_reference_when_still(scene, viewer, shots_dir):
    asset, cameras, _ = scene
    camera = cameras[1]
    supersampled = render_supersampled(asset, camera, subrays=16)
    viewer.set(camera=camera, aa="off", mode="full")
    no_aa = viewer.render(1)
    viewer.set(aa="taa")
    viewer.reset_history()
    still = viewer.render(16)
    save(shots_dir, "textured_taa_still", still)
    save(shots_dir, "textured_reference_16x", supersampled)
    converged = psnr(as_float(still), supersampled)
    aliased = psnr(as_float(no_aa), supersampled)
    assert converged >= 45.0, (converged, aliased)
    assert converged > aliased + 5.0


def test_model_b_taa_beats_no_aa_under_a_slow_camera_move(scene, viewer, shots_dir):
    asset, cameras, _ = scene
    final = cameras[3]
    supersampled = render_supersampled(asset, final, subrays=16)
    viewer.set(camera=final, aa="off", mode="full")
    no_aa = viewer.render(1)
    viewer.set(aa="taa")
    viewer.reset_history()
    for k in range(-23, 1):  # 0.1 degrees a frame, as model A's test
        viewer.set(camera=orbit(final, 0.1 * k))
        moving = viewer.render(1)
    save(shots_dir, "textured_taa_moving", moving)
    assert psnr(as_float(moving), supersampled) > psnr(as_float(no_aa), supersampled) + 0.5


def test_model_b_debug_modes_split_the_colour(scene, viewer):
    """Diffuse only plus view-dependent only is the full colour wherever nothing clips."""
    asset, cameras, _ = scene
    viewer.set(camera=cameras[0], aa="off")
    parts = {}
    for mode in ("full", "diffuse", "specular", "normals"):
        viewer.set(mode=mode)
        parts[mode] = viewer.render(1).astype(np.int32)
    viewer.set(mode="full")
    covered = next(rasterise_views(asset.vertices, asset.faces, [cameras[0]])).covered
    unclipped = covered & (parts["full"].max(axis=-1) < 250)
    mismatched = np.abs(parts["diffuse"] + parts["specular"] - parts["full"]).max(axis=-1) > 2
    assert mismatched[unclipped].mean() < 0.002
    assert parts["specular"][covered].mean() > 5.0  # the lobes are there
    assert np.abs(parts["normals"] - parts["full"]).mean() > 10


def test_the_page_names_model_b_and_its_bytes_on_the_gpu(scene, chromium_executable, shots_dir):
    asset, _, folder = scene
    with serve_folder(folder) as url, Chromium(480, 270, chromium_executable) as browser:
        page = browser.open(f"{url}/viewer/index.html?camera=orbit_001")
        page.evaluate("kiln.ready.then(() => true)")
        hud = page.wait_for(
            "/ms\\/frame/.test(document.getElementById('hud').textContent) && "
            "document.getElementById('hud').textContent"
        )
        gpu = page.evaluate("kiln.gpuBytes")
        page.screenshot(shots_dir / "viewer_textured_interactive.png")
    vertices, faces = len(asset.vertices), len(asset.faces)
    assert gpu["buffers"] == vertices * (12 + 4) + faces * 3 * 4  # POSITION, COLOR_0, indices
    assert gpu["textures"] == 4 * (3 * GROUPS * TRIPLANE**2 + GROUPS * VOXELS**3)
    assert gpu["total"] == gpu["buffers"] + gpu["textures"]
    assert f"model B: triplanes 3×{TRIPLANE}² + voxels {VOXELS}³" in hud
    assert f"{gpu['total'] / 1e6:.1f} MB on the GPU" in hud and "orbit_001" in hud

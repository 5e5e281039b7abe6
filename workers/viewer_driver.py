"""The web viewer driven from Python: a static file server on 127.0.0.1 for a folder holding
`scene.glb.gz` and `viewer/index.html` (what the export stage writes), and `ViewerPage`, the
viewer open in headless Chromium (workers/headless_chromium.py) with its animation loop off,
so that every frame is one a script asked for. The viewer's tests and `kiln bench viewer`
use these; `read` returns exactly the bytes the canvas shows.
"""

from __future__ import annotations

import base64
import contextlib
import functools
import json
import threading
import urllib.parse
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import numpy as np

from pipeline.cameras import Camera
from pipeline.viewer_bundle import write_viewer
from workers.headless_chromium import Chromium, Page


class _QuietHandler(SimpleHTTPRequestHandler):
    def log_message(self, format, *args) -> None:  # noqa: A002 (the base class's name)
        pass


@contextlib.contextmanager
def serve_folder(folder: Path, host: str = "127.0.0.1", port: int = 0) -> Iterator[str]:
    """Serves `folder` over HTTP (on a free port unless `port` is given) while in the block;
    yields the base URL."""
    handler = functools.partial(_QuietHandler, directory=str(folder))
    server = ThreadingHTTPServer((host, port), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield f"http://{host}:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()
        thread.join()


def write_export_folder(folder: Path, glb_gz: bytes) -> Path:
    """`folder/scene.glb.gz` and `folder/viewer/index.html`, as the export stage lays them."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "scene.glb.gz").write_bytes(glb_gz)
    write_viewer(folder / "viewer")
    return folder


class ViewerPage:
    """The viewer at `base_url/viewer/index.html` in `browser`, loaded and ready."""

    def __init__(self, browser: Chromium, base_url: str, scene: str = "../scene.glb.gz") -> None:
        query = urllib.parse.urlencode({"scene": scene, "loop": "0", "hud": "0", "aa": "off"})
        self.page: Page = browser.open(f"{base_url}/viewer/index.html?{query}")
        self.page.evaluate("window.kiln.ready.then(() => true)", timeout=120)

    def set_size(self, width: int, height: int) -> None:
        self.page.set_viewport(width, height)

    def set(
        self,
        camera: Camera | None = None,
        aa: str | None = None,
        mode: str | None = None,
        shader: str | None = None,
    ) -> None:
        """Options as the URL names them (aa off|taa, mode, shader sg|plain); None keeps one."""
        given = (("aa", aa), ("mode", mode), ("shader", shader))
        options = {k: v for k, v in given if v is not None}
        if options:
            self.page.evaluate(f"kiln.setOptions({json.dumps(options)})")
        if camera is not None:
            self.page.evaluate(f"kiln.setCamera({json.dumps(camera.to_dict())})")

    def reset_history(self) -> None:
        self.page.evaluate("kiln.resetHistory()")

    def render(self, frames: int = 1) -> np.ndarray:
        """Draws `frames` frames; returns the last as [H, W, 3] uint8, top row first."""
        result = self.page.evaluate(f"kiln.renderFrames({int(frames)}), kiln.readPixels()")
        pixels = np.frombuffer(base64.b64decode(result["data"]), np.uint8)
        return pixels.reshape(result["height"], result["width"], 3)

    def info(self) -> dict:
        """The browser's WebGL renderer and version, and the scene's face count."""
        return self.page.evaluate(
            "(() => { const gl = kiln.gl; const d = gl.getExtension('WEBGL_debug_renderer_info');"
            " return {renderer: d ? gl.getParameter(d.UNMASKED_RENDERER_WEBGL) : "
            "gl.getParameter(gl.RENDERER), version: gl.getParameter(gl.VERSION),"
            " user_agent: navigator.userAgent, faces: kiln.faces}; })()"
        )

    def measure(self, frames: int) -> list[float]:
        """Milliseconds per frame for `frames` frames, each waited for on the GPU."""
        return self.page.evaluate(f"kiln.measure({int(frames)})", timeout=600)

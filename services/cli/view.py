"""`kiln view PATH`: the web viewer on this machine, without the API.

PATH is an export folder (holding scene.glb.gz), a job folder (holding export/), or a
scene.glb / scene.glb.gz file. The scene and the viewer bundle are laid out in a scratch folder
(the scene linked, not copied; a bare .glb gzipped on the way) and served over HTTP on
127.0.0.1 until Ctrl-C; the URL printed opens it. Browsers do not fetch files from file://
pages, hence the server.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
import urllib.parse
import webbrowser
from pathlib import Path

from pipeline.errors import InputError
from services.cli.console import err_console, out_console


def add_parser(subparsers) -> None:
    parser = subparsers.add_parser(
        "view",
        help="open an exported scene in the web viewer (a local static server)",
        description="Serve an exported scene and the web viewer on 127.0.0.1 until Ctrl-C. "
        "PATH: an export folder, a job folder (with export/) or a scene.glb[.gz].",
    )
    parser.add_argument("path", type=Path, help="export folder, job folder or scene file")
    parser.add_argument("--host", default="127.0.0.1", help="address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=8001, help="port (default 8001; 0: any)")
    parser.add_argument("--camera", help="start at this training camera (index or name)")
    parser.add_argument("--open", action="store_true", help="open the default browser too")
    parser.set_defaults(run=run)


def find_scene(path: Path) -> Path:
    """The scene file PATH names: itself, PATH/scene.glb.gz or PATH/export/scene.glb.gz."""
    path = Path(path)
    for candidate in (path, path / "scene.glb.gz", path / "export" / "scene.glb.gz"):
        if candidate.is_file() and candidate.name.endswith((".glb", ".glb.gz")):
            return candidate
    raise InputError(
        f"no scene at {path}: give an export folder, a job folder (with export/) or a "
        "scene.glb / scene.glb.gz file"
    )


def lay_out(scene: Path, folder: Path) -> Path:
    """`folder/scene.glb.gz` (linked, or gzipped from a .glb) and `folder/viewer/index.html`."""
    from pipeline.gltf_export import gzip_bytes  # loads JAX: only when a .glb is given
    from pipeline.viewer_bundle import write_viewer

    target = folder / "scene.glb.gz"
    if scene.name.endswith(".gz"):
        os.symlink(scene.resolve(), target)
    else:
        target.write_bytes(gzip_bytes(scene.read_bytes()))
    write_viewer(folder / "viewer")
    return folder


def run(args: argparse.Namespace) -> int:
    from workers.viewer_driver import serve_folder

    scene = find_scene(args.path)
    with tempfile.TemporaryDirectory(prefix="kiln-view-") as tmp:
        folder = lay_out(scene, Path(tmp))
        try:
            server = serve_folder(folder, host=args.host, port=args.port)
            base = server.__enter__()
        except OSError as err:
            raise InputError(f"cannot listen on {args.host}:{args.port}: {err.strerror}") from None
        try:
            query = f"?{urllib.parse.urlencode({'camera': args.camera})}" if args.camera else ""
            url = f"{base}/viewer/index.html{query}"
            out_console.print(f"viewer: {url}")
            err_console.print(f"serving {scene} (Ctrl-C stops)")
            if args.open:
                webbrowser.open(url)
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            return 0
        finally:
            server.__exit__(None, None, None)

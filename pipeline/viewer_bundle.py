"""The web viewer as one self-contained file: `export/viewer/index.html`.

The viewer's sources live beside this module in `pipeline/viewer/` (plain JavaScript, no build
step, no library, nothing fetched from a CDN): `index.html` names its scripts with
`<script src="NAME.js"></script>`, and `viewer_html` inlines each one, so the bundle is a single
HTML file that works from any HTTP(S) location: object storage, the API's `/viewer/{job}`, a
static file server. It loads `?scene=URL`, by default `../scene.glb.gz` beside the viewer
folder. What the viewer draws is pipeline/reference_renderer.py's picture; the tests hold the
two to each other in headless Chromium.
"""

from __future__ import annotations

import re
from functools import cache
from pathlib import Path

SOURCE_DIR = Path(__file__).with_name("viewer")
_SCRIPT = re.compile(r'<script src="([\w.-]+\.js)"></script>')


@cache
def viewer_html() -> str:
    """index.html with every script it names inlined."""
    page = (SOURCE_DIR / "index.html").read_text(encoding="utf-8")

    def inline(match: re.Match) -> str:
        source = (SOURCE_DIR / match.group(1)).read_text(encoding="utf-8")
        if "</script" in source:
            raise ValueError(f"{match.group(1)} contains '</script', which cannot be inlined")
        return f"<script>\n// {match.group(1)}\n{source}</script>"

    return _SCRIPT.sub(inline, page)


def write_viewer(folder: Path) -> Path:
    """Writes `folder/index.html` (the bundle); returns its path."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "index.html"
    path.write_text(viewer_html(), encoding="utf-8")
    return path

"""`/dashboard`: one HTML page with its script and style, all served from this package (no
CDN). The page itself needs no key: it holds no data, and asks the jobs API for everything
with the key the user gives it (see `services/api/dashboard/dashboard.js`)."""

from __future__ import annotations

from pathlib import Path

from fastapi import APIRouter
from fastapi.responses import Response

router = APIRouter(prefix="/dashboard", tags=["dashboard"])
FOLDER = Path(__file__).resolve().parent.parent / "dashboard"
# Scripts and styles from this server only; the API is same-origin.
HEADERS = {
    "Content-Security-Policy": "default-src 'self'; img-src 'self' data:; frame-ancestors 'none'",
    "X-Content-Type-Options": "nosniff",
    "Cache-Control": "no-cache",
}


def _file(name: str, media_type: str) -> Response:
    return Response((FOLDER / name).read_bytes(), media_type=media_type, headers=HEADERS)


@router.get("", response_class=Response, responses={200: {"content": {"text/html": {}}}})
def dashboard_page() -> Response:
    """The dashboard: jobs with state and progress; per job the stage time table beside BOG's
    hours and the field's training curve; refreshes itself (`?refresh=SECONDS`, default 5).
    The API key is asked for once and kept in the browser (`?key=...` also works)."""
    return _file("index.html", "text/html; charset=utf-8")


@router.get("/dashboard.js", include_in_schema=False)
def dashboard_script() -> Response:
    return _file("dashboard.js", "text/javascript; charset=utf-8")


@router.get("/dashboard.css", include_in_schema=False)
def dashboard_style() -> Response:
    return _file("dashboard.css", "text/css; charset=utf-8")

"""The web viewer over the API: a signed link per job (services/viewer_links.py), the job's own
viewer bundle (`export/viewer/index.html`) and its scene, streamed from the artifact store with
either backend.

  GET /v1/jobs/{job}/viewer          (API key) -> {"url": "/viewer/{job}?token=...",
                                     "storage_url": presigned page#scene=... (S3) or null}
  GET /viewer/{job}?token=T          -> 307 to the page, with the scene's URL filled in
  GET /viewer/{job}/index.html?token=T&scene=...
  GET /viewer/{job}/scene.glb.gz?token=T
"""

from __future__ import annotations

import datetime as dt
import urllib.parse
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query
from fastapi.responses import HTMLResponse, RedirectResponse, StreamingResponse

from pipeline.errors import ArtifactNotFound
from services.api.deps import OwnedJob, SettingsDep, StoreDep
from services.viewer_links import LinkRefused, load_secret, sign, verify
from workers.artifact_store import ArtifactStore
from workers.stage_manifest import job_key

router = APIRouter(tags=["viewer"])
JobId = Annotated[str, Path(max_length=64)]
Token = Annotated[str | None, Query(description="from GET /v1/jobs/{job}/viewer")]
SCENE = "export/scene.glb.gz"
PAGE = "export/viewer/index.html"
MAX_S = 7 * 24 * 3600  # the longest a presigned URL may live


@router.get("/v1/jobs/{job_id}/viewer")
def viewer_link(job: OwnedJob, settings: SettingsDep, store: StoreDep) -> dict:
    """A link that opens the finished scene in the web viewer, no API key needed, until it
    expires; with the S3 backend also one straight into object storage (`storage_url`, as
    long, up to the 7 days a presigned URL may live)."""
    if job.state != "succeeded":
        raise HTTPException(409, f"job {job.id} is {job.state}: the viewer opens once it succeeds")
    secret = load_secret(settings.viewer_secret, settings.data_dir)
    token, expiry = sign(secret, job.id, settings.viewer_link_ttl_s)
    return {
        "url": f"/viewer/{job.id}?token={token}",
        "expires_at": dt.datetime.fromtimestamp(expiry, dt.UTC).isoformat(),
        "storage_url": storage_link(store, job.id, min(int(settings.viewer_link_ttl_s), MAX_S)),
    }


def storage_link(store: ArtifactStore, job_id: str, expires_s: int) -> str | None:
    """The viewer straight from object storage, where the backend presigns (S3): the page's
    presigned URL with the scene's in its #fragment (a presigned URL takes no extra query
    parameters); None for the directory store."""
    page = store.presigned_url(job_key(job_id, PAGE), expires_s)
    scene = store.presigned_url(job_key(job_id, SCENE), expires_s)
    if page is None or scene is None:
        return None
    return f"{page}#{urllib.parse.urlencode({'scene': scene})}"


@router.get("/viewer/{job_id}", include_in_schema=False)
def open_viewer(job_id: JobId, settings: SettingsDep, token: Token = None) -> RedirectResponse:
    _check(settings, job_id, token)
    scene = f"scene.glb.gz?{urllib.parse.urlencode({'token': token})}"
    query = urllib.parse.urlencode({"token": token, "scene": scene})
    return RedirectResponse(f"/viewer/{job_id}/index.html?{query}", status_code=307)


@router.get("/viewer/{job_id}/index.html", response_class=HTMLResponse, include_in_schema=False)
def viewer_page(job_id: JobId, settings: SettingsDep, store: StoreDep, token: Token = None):
    _check(settings, job_id, token)
    try:
        page = store.get_bytes(job_key(job_id, PAGE))
    except ArtifactNotFound:
        raise HTTPException(404, f"job {job_id} was exported without a viewer") from None
    return HTMLResponse(page, headers={"Cache-Control": "private, max-age=300"})


@router.get("/viewer/{job_id}/scene.glb.gz", include_in_schema=False)
def viewer_scene(job_id: JobId, settings: SettingsDep, store: StoreDep, token: Token = None):
    _check(settings, job_id, token)
    key = job_key(job_id, SCENE)
    if not store.exists(key):
        raise HTTPException(404, f"job {job_id} has no exported scene")
    return StreamingResponse(store.open_stream(key), media_type="application/gzip")


def _check(settings, job_id: str, token: str | None) -> None:
    try:
        verify(load_secret(settings.viewer_secret, settings.data_dir), job_id, token)
    except LinkRefused as refusal:
        raise HTTPException(
            403, f"{refusal}: ask the API for a new one (GET /v1/jobs/{job_id}/viewer)"
        ) from None

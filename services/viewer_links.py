"""Signed viewer links: what lets a browser open a job's scene without an API key.

A browser that follows a link cannot send `Authorization: Bearer`, so the API hands out
`/viewer/{job}?token=T` instead (GET /v1/jobs/{job}/viewer, with the key). The token is
`<expiry>.<signature>`: the expiry in Unix seconds and an HMAC-SHA256 of "job.expiry" under the
service's viewer secret, URL-safe base64. It opens that one job's viewer and scene until it
expires, and nothing else; rotating the secret revokes every link.

The secret is `KILN_VIEWER_SECRET` (give every API replica the same one), else a random one
kept in `<KILN_DATA_DIR>/viewer-secret` (created on first use, mode 0600), so links outlive a
restart of the embedded service.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import secrets
import time
from pathlib import Path


class LinkRefused(Exception):
    """The token is malformed, for another job, forged or expired; the message says which."""


def load_secret(configured: str | None, data_dir: Path) -> bytes:
    if configured:
        return configured.encode("utf-8")
    path = Path(data_dir) / "viewer-secret"
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        with os.fdopen(descriptor, "w") as file:
            file.write(secrets.token_hex(32))
    return path.read_text().strip().encode("utf-8")


def sign(secret: bytes, job_id: str, ttl_s: float, now: float | None = None) -> tuple[str, int]:
    """A token for `job_id` valid for `ttl_s` seconds; returns (token, expiry)."""
    expiry = int((time.time() if now is None else now) + ttl_s)
    return f"{expiry}.{_signature(secret, job_id, expiry)}", expiry


def verify(secret: bytes, job_id: str, token: str | None, now: float | None = None) -> None:
    """Raises LinkRefused unless `token` opens `job_id` now."""
    if not token:
        raise LinkRefused("this viewer link has no token")
    expiry_text, _, signature = token.partition(".")
    if not expiry_text.isdigit() or not signature:
        raise LinkRefused("this viewer link's token is malformed")
    expiry = int(expiry_text)
    if not hmac.compare_digest(signature, _signature(secret, job_id, expiry)):
        raise LinkRefused("this viewer link's token is not valid for this job")
    if (time.time() if now is None else now) > expiry:
        raise LinkRefused("this viewer link has expired")


def _signature(secret: bytes, job_id: str, expiry: int) -> str:
    digest = hmac.new(secret, f"{job_id}.{expiry}".encode(), hashlib.sha256).digest()
    return base64.urlsafe_b64encode(digest).rstrip(b"=").decode("ascii")

"""What the API accepts and returns: one schema per direction, never a stored row as it is."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, Field

JobState = Literal["uploading", "queued", "running", "succeeded", "failed", "cancelled"]


class JobCreate(BaseModel):
    method: Literal["bakedsdf", "bog"] = "bakedsdf"
    preset: str = Field("preview", description="tiny, preview, standard or paper")
    overrides: list[str] = Field(
        default_factory=list, description="config assignments such as field.steps=5000"
    )
    idempotency_key: str | None = Field(
        None, max_length=200, description="a repeated create with this key returns the same job"
    )


class JobPublic(BaseModel):
    id: str
    method: str
    preset: str
    overrides: list[str]
    state: JobState
    stage: str | None
    percent: float
    error: str | None
    error_stage: str | None
    upload_files: int
    upload_bytes: int
    created_at: datetime
    queued_at: datetime | None
    started_at: datetime | None
    finished_at: datetime | None
    links: dict[str, str]


class JobsPublic(BaseModel):
    jobs: list[JobPublic]
    total: int
    offset: int
    limit: int


class FilePublic(BaseModel):
    name: str
    size: int
    sha256: str


class UploadPublic(BaseModel):
    stored: list[FilePublic]
    upload_files: int
    upload_bytes: int


class UploadCreate(BaseModel):
    name: str = Field(min_length=1, max_length=255, description="the file's name")
    size: int = Field(ge=1, description="the file's size in bytes")
    sha256: str = Field(pattern="^[0-9a-fA-F]{64}$", description="the file's sha256, hex")
    chunk_size: int | None = Field(
        None, description="bytes per chunk (16 KiB..64 MiB); the server's default if left out"
    )


class UploadSessionPublic(BaseModel):
    id: str
    name: str
    size: int
    sha256: str
    chunk_size: int
    chunks: int
    received: list[int] = Field(description="indices of the chunks stored so far")
    missing: list[int] = Field(description="indices still to PUT")
    received_bytes: int
    links: dict[str, str]


class ArtifactPublic(BaseModel):
    key: str
    size: int


class Problem(BaseModel):
    """Every refusal: `detail` says what is wrong (for a malformed request, FastAPI's list of
    validation errors)."""

    detail: str | list[dict[str, Any]]


REFUSALS = {
    status: {"model": Problem, "description": description}
    for status, description in {
        401: "no API key, or not a valid one",
        404: "no such job (or upload, or artifact) for this API key",
        409: "the job is not in a state that allows this",
        413: "over a size or count limit",
        422: "a malformed request, or input Kiln cannot use",
    }.items()
}

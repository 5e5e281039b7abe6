"""What the API accepts and returns: one schema per direction, never a stored row as it is."""

from __future__ import annotations

from datetime import datetime
from typing import Literal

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


class ArtifactPublic(BaseModel):
    key: str
    size: int


class Problem(BaseModel):
    detail: str

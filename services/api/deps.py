"""The dependencies every route shares, written once: settings, repository, store, the caller's
key and the caller's job (404 for a job that is not theirs)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Path, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from services.job_database import JobRecord, JobRepository, KeyRecord
from services.settings import Settings
from workers.artifact_store import ArtifactStore

_bearer = HTTPBearer(auto_error=False, description="an API key: `kiln keys create --name NAME`")


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_repository(request: Request) -> JobRepository:
    return request.app.state.repository


def get_store(request: Request) -> ArtifactStore:
    return request.app.state.store


SettingsDep = Annotated[Settings, Depends(get_settings)]
RepositoryDep = Annotated[JobRepository, Depends(get_repository)]
StoreDep = Annotated[ArtifactStore, Depends(get_store)]


def current_key(
    repository: RepositoryDep,
    credentials: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)],
) -> KeyRecord:
    if credentials is None:
        raise HTTPException(401, "send an API key as 'Authorization: Bearer <key>'")
    key = repository.authenticate(credentials.credentials)
    if key is None:
        raise HTTPException(401, "the API key is not valid; create one with `kiln keys create`")
    return key


CurrentKey = Annotated[KeyRecord, Depends(current_key)]


def owned_job(
    job_id: Annotated[str, Path(max_length=64)], key: CurrentKey, repository: RepositoryDep
) -> JobRecord:
    job = repository.get_job(job_id, key)
    if job is None:
        raise HTTPException(404, f"no job {job_id!r} for this API key")
    return job


OwnedJob = Annotated[JobRecord, Depends(owned_job)]

"""The service's settings, read from `KILN_*` environment variables (pydantic-settings).

Embedded defaults need no set-up: `KILN_DATA_DIR` (./kiln-data) holds the SQLite job database
and the directory artifact store, and jobs run on a local Ray. A deployment points
`KILN_DATABASE_URL` at PostgreSQL, `KILN_STORE_URL` at S3 (`s3://bucket/prefix`, with the
usual AWS variables and `KILN_S3_ENDPOINT_URL`) and `KILN_RAY_JOBS_ADDRESS` at a Ray cluster's
Jobs API (each job's driver runs on the cluster) or `KILN_RAY_ADDRESS` at a cluster the drivers
beside the API send their stages to.
Outside `KILN_ENVIRONMENT=development` the embedded database and store are refused, and a
viewer-link secret (`KILN_VIEWER_SECRET`, shared by every replica) is required.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MB = 1 << 20


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="KILN_", frozen=True)

    environment: Literal["development", "production"] = "development"
    data_dir: Path = Path("kiln-data")
    database_url: str | None = None
    store_url: str | None = None
    ray_address: str | None = Field(
        None,
        description="the Ray cluster a job's driver, run beside the API, sends its stages to "
        "(RAY_ADDRESS: ray://HEAD:10001 through Ray Client, or a GCS address on a Ray node)",
    )
    ray_jobs_address: str | None = Field(
        None,
        pattern=r"^https?://",
        description="cluster mode: each job's driver is a Ray job submitted to the cluster "
        "through the Ray Jobs API at this address (http://HEAD:8265), so it runs there and "
        "outlives an API restart; takes precedence over ray_address",
    )
    ray_jobs_python: str = Field(
        "python", description="the cluster's Python that runs `-m workers.job_process`"
    )
    max_concurrent_jobs: int = Field(1, ge=1)
    max_file_bytes: int = Field(100 * MB, ge=1, description="one photo")
    max_upload_bytes: int = Field(8 * 1024 * MB, ge=1, description="one job's photos in all")
    max_images: int = Field(2000, ge=3)
    max_zip_ratio: float = Field(200.0, gt=1, description="uncompressed / compressed, per entry")
    heartbeat_timeout_s: float = Field(120.0, gt=0, description="a silent driver is requeued")
    driver_runs: int = Field(
        3,
        ge=1,
        description="a driver killed by a signal (out of memory, a killed process) is "
        "restarted, resuming from its last complete stage, until the job has had this many",
    )
    viewer_secret: str | None = Field(None, description="signs viewer links (viewer_links.py)")
    viewer_link_ttl_s: float = Field(7 * 24 * 3600.0, gt=0, description="a viewer link's life")

    @model_validator(mode="after")
    def _no_embedded_defaults_in_production(self) -> Settings:
        if self.environment != "production":
            return self
        if not (self.database_url and self.store_url):
            raise ValueError(
                "KILN_ENVIRONMENT=production needs KILN_DATABASE_URL and KILN_STORE_URL "
                "(the embedded SQLite database and directory store are for development)"
            )
        if not self.viewer_secret:
            raise ValueError(
                "KILN_ENVIRONMENT=production needs KILN_VIEWER_SECRET (one value for every API "
                "replica: a secret each replica made for itself would not open the others' "
                "viewer links)"
            )
        return self

    @property
    def database(self) -> str:
        return self.database_url or f"sqlite:///{(self.data_dir / 'kiln.db').resolve()}"

    @property
    def store(self) -> str:
        return self.store_url or (self.data_dir / "store").resolve().as_uri()

"""The FastAPI application, built by `create_app` (no import-time globals: tests build their
own with their own settings).

The app owns one `JobRepository` (the job database), one artifact store, its Prometheus
metrics (`/metrics`, `services.metrics`) and, unless told not to, one `Dispatcher` that runs
committed jobs as driver processes; the dispatcher starts and stops with the app (lifespan).
A user's mistake (`InputError`) is answered 422 with its message; every other error is a 500
without internals.
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST

from pipeline.errors import ArtifactNotFound, InputError
from services.api.routes import dashboard, jobs, uploads, viewer
from services.dispatcher import Dispatcher
from services.job_database import (
    JobRecord,
    JobRepository,
    JobStateError,
    create_schema,
    make_engine,
)
from services.metrics import HttpMetrics, ServiceMetrics
from services.settings import Settings
from workers.artifact_store import open_store
from workers.stage_manifest import job_key


def create_app(settings: Settings | None = None, *, dispatch: bool = True) -> FastAPI:
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.database)
    create_schema(engine)
    repository = JobRepository(engine)
    store = open_store(settings.store)
    metrics = ServiceMetrics(repository.counts_by_state)

    def claimed(job: JobRecord) -> None:
        metrics.job_claimed((job.started_at - job.queued_at).total_seconds())

    def finished(job_id: str) -> None:
        try:
            metrics.job_timings(store.get_json(job_key(job_id, "report/timings.json")))
        except ArtifactNotFound:
            pass  # the driver ended before writing its time table

    dispatcher = (
        Dispatcher(repository, settings, on_claimed=claimed, on_finished=finished)
        if dispatch
        else None
    )

    @asynccontextmanager
    async def lifespan(_: FastAPI):
        if dispatcher:
            dispatcher.start()
        yield
        if dispatcher:
            dispatcher.stop()
        engine.dispose()

    app = FastAPI(
        title="Kiln",
        version="0.1.0",
        summary="Photos in, a real-time renderable 3D scene out (BakedSDF, Binary Opacity Grids).",
        lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.repository = repository
    app.state.store = store
    app.state.metrics = metrics
    app.state.dispatcher = dispatcher
    app.state.dispatcher_cancel = dispatcher.cancel if dispatcher else (lambda _: None)
    app.include_router(jobs.router)
    app.include_router(viewer.router)
    app.include_router(uploads.router)
    app.include_router(dashboard.router)
    app.add_middleware(HttpMetrics, metrics=metrics)

    @app.exception_handler(JobStateError)
    async def state_error(_: Request, err: JobStateError) -> JSONResponse:
        return JSONResponse({"detail": str(err)}, status_code=409)

    @app.exception_handler(InputError)
    async def input_error(_: Request, err: InputError) -> JSONResponse:
        return JSONResponse({"detail": str(err)}, status_code=422)

    @app.get("/healthz", tags=["service"])
    def healthz() -> dict:
        return {"status": "ok"}

    @app.get("/metrics", tags=["service"], response_class=PlainTextResponse)
    def prometheus_metrics() -> Response:
        """Prometheus metrics (text exposition format); no API key needed."""
        return Response(metrics.exposition(), media_type=CONTENT_TYPE_LATEST)

    return app

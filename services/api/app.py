"""The FastAPI application, built by `create_app` (no import-time globals: tests build their
own with their own settings).

The app owns one `JobRepository` (the job database), one artifact store and, unless told not
to, one `Dispatcher` that runs committed jobs as driver processes; they start and stop with the
app (lifespan). A user's mistake (`InputError`) is answered 422 with its message; every other
error is a 500 without internals.
"""

from __future__ import annotations

from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

from pipeline.errors import InputError
from services.api.routes import jobs
from services.dispatcher import Dispatcher
from services.job_database import JobRepository, JobStateError, create_schema, make_engine
from services.settings import Settings
from workers.artifact_store import open_store


def create_app(settings: Settings | None = None, *, dispatch: bool = True) -> FastAPI:
    settings = settings or Settings()
    settings.data_dir.mkdir(parents=True, exist_ok=True)
    engine = make_engine(settings.database)
    create_schema(engine)
    repository = JobRepository(engine)
    dispatcher = Dispatcher(repository, settings) if dispatch else None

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
    app.state.store = open_store(settings.store)
    app.state.dispatcher = dispatcher
    app.state.dispatcher_cancel = dispatcher.cancel if dispatcher else (lambda _: None)
    app.include_router(jobs.router)

    @app.exception_handler(JobStateError)
    async def state_error(_: Request, err: JobStateError) -> JSONResponse:
        return JSONResponse({"detail": str(err)}, status_code=409)

    @app.exception_handler(InputError)
    async def input_error(_: Request, err: InputError) -> JSONResponse:
        return JSONResponse({"detail": str(err)}, status_code=422)

    @app.get("/healthz", tags=["service"])
    def healthz() -> dict:
        return {"status": "ok"}

    return app

"""The FastAPI application: routers per resource, settings from the environment, the error model, limits,
metrics, jobs, the demo database and the web page (`/`, `/ui/`)."""

from __future__ import annotations

import platform
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

import lidarplace
from lidarplace.models.allocator import keep_freed_memory
from lidarplace.service.databases import Databases
from lidarplace.service.demo import create_demo, is_first_start
from lidarplace.service.errors import install_error_handlers
from lidarplace.service.jobs.manager import JobManager
from lidarplace.service.limits import BodySizeLimit
from lidarplace.service.metrics import Metrics, MetricsMiddleware
from lidarplace.service.routers import databases, jobs, places, query
from lidarplace.service.settings import Settings
from lidarplace.service.threads import one_torch_thread_by_default

UI = Path(__file__).resolve().parent / "ui"  # the page: plain HTML, CSS and JavaScript, nothing to build


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or Settings()
    one_torch_thread_by_default()
    keep_freed_memory()  # query bodies and payloads are megabytes too, also for encoders without torch
    wants_demo = settings.demo and is_first_start(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if wants_demo:
            create_demo(settings)
        app.state.jobs.start()
        try:
            yield
        finally:
            app.state.jobs.stop()
            app.state.databases.close()

    app = FastAPI(title="lidarplace", version=lidarplace.__version__, lifespan=lifespan,
                  description="LiDAR place recognition: top-N places and pose for a scan.")
    app.state.settings = settings
    app.state.jobs = JobManager(settings)
    app.state.databases = Databases(settings, app.state.jobs.encoding_here)
    app.state.metrics = Metrics(app)
    install_error_handlers(app)
    for router in (databases.router, places.router, query.router, jobs.router):
        app.include_router(router)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins, allow_methods=["*"],
                           allow_headers=["*"])
    app.add_middleware(BodySizeLimit, limit=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)

    app.mount("/ui", StaticFiles(directory=UI, html=True), name="ui")

    @app.get("/", include_in_schema=False)
    def page() -> RedirectResponse:
        return RedirectResponse("/ui/")

    @app.get("/health", tags=["meta"])
    def health() -> dict:
        return {"status": "ok"}

    @app.get("/v1/version", tags=["meta"])
    def version() -> dict:
        import faiss
        import numpy
        import open3d
        import torch

        return {"lidarplace": lidarplace.__version__, "python": platform.python_version(),
                "torch": torch.__version__, "numpy": numpy.__version__, "faiss": faiss.__version__,
                "open3d": open3d.__version__}

    @app.get("/metrics", tags=["meta"], response_class=Response)
    def metrics(request: Request) -> Response:
        return Response(generate_latest(request.app.state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    return app

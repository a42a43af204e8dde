"""The FastAPI application: REST API under /api, the browser UI from web/."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

import torch
from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from .api import jobs, maps, queries
from .api.auth import ensure_admin_token
from .api.limits import BodyLimit
from .db.session import Database
from .jobs.runner import JobRunner
from .settings import Settings, get_settings

log = logging.getLogger("atig")
WEB = Path(__file__).resolve().parents[1] / "web"


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    db = Database(settings.resolved_database_url())

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # one torch thread: on 2 cores, 2 threads ran this workload ~22x slower
        torch.set_num_threads(settings.torch_threads)
        db.migrate()
        generated = ensure_admin_token(db, settings.admin_token)
        app.state.generated_admin_token = generated
        if generated:
            log.warning("generated admin token (shown once): %s", generated)
        runner = JobRunner(db) if settings.run_jobs else None
        app.state.runner = runner
        if runner is not None:
            await runner.start()
        try:
            yield
        finally:
            if runner is not None:
                await runner.stop()
            db.engine.dispose()

    app = FastAPI(
        title="ATIG-DIRL",
        summary="Active task-inference-guided deep inverse reinforcement learning, as a service",
        version="0.1.0", lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.runner = None
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST"], allow_headers=["Authorization",
                                                                          "Content-Type",
                                                                          "Last-Event-ID"])

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = []
        for e in exc.errors():
            errors.append({"loc": list(e.get("loc", ())), "msg": e.get("msg", ""),
                           "type": e.get("type", "")})
        return JSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT,
                            content={"detail": errors})

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
            # every method the path takes, not only those of the first route that matched
            allowed: set[str] = set()
            for route in app.routes:
                if isinstance(route, APIRoute):
                    match, _ = route.matches(request.scope)
                    if match in (Match.FULL, Match.PARTIAL):
                        allowed |= route.methods or set()
            headers["Allow"] = ", ".join(sorted(allowed))
        return JSONResponse({"detail": exc.detail}, status_code=exc.status_code, headers=headers)

    app.include_router(maps.router)
    app.include_router(jobs.router)
    app.include_router(queries.router)

    @app.get("/api/health", tags=["meta"], summary="Liveness (no token needed)")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    if (WEB / "static").is_dir():
        app.mount("/static", StaticFiles(directory=WEB / "static"), name="static")

    def page(name: str):
        def serve() -> FileResponse:
            return FileResponse(WEB / name)
        return serve

    for route, name in (("/", "index.html"), ("/jobs/{job_id}", "job.html"),
                        ("/answer/{job_id}", "answer.html")):
        if (WEB / name).exists():
            app.add_api_route(route, page(name), include_in_schema=False)
    return app

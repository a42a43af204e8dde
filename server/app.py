"""The FastAPI application: REST API under /api, the browser UI from web/."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request, status
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, JSONResponse, Response
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match, Mount

from .api import demonstrators, jobs, maps, metrics, queries, webhooks
from .api.auth import authenticate, ensure_admin_token
from .api.limits import RequestGate
from .api.quotas import Quota
from .api.security import SecurityHeaders
from .api.streams import EventHub
from .connections import GuardedH11Protocol
from .db.session import Database
from .jobs.budget import StepBudget
from .jobs.dispatcher import QueueDispatcher
from .jobs.executor import IdleExecutor
from .jobs.runner import JobRunner
from .jobs.webhooks import WebhookDeliverer, delivery_counts
from .settings import Settings, get_settings
from .threads import apply_torch_threads
from .vocabulary import es_module

log = logging.getLogger("atig")
WEB = Path(__file__).resolve().parents[1] / "web"
#: the HTTP protocol uvicorn serves the app with: h11 (left to choose, uvicorn takes httptools
#: wherever that is installed, and httptools answers a malformed request itself, in plain
#: text, where the API promises JSON), guarded by a request-head timeout and a connection
#: cap (:mod:`server.connections`)
HTTP_PROTOCOL = GuardedH11Protocol


def create_app(settings: Settings | None = None) -> FastAPI:
    settings = settings or get_settings()
    db = Database(settings.resolved_database_url())
    GuardedH11Protocol.configure(settings.header_timeout_seconds, settings.max_connections)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        # the in-process executor trains here, and evaluations may run here
        apply_torch_threads(settings.torch_threads)
        db.migrate()
        generated = ensure_admin_token(db, settings.admin_token)
        app.state.generated_admin_token = generated
        if generated:
            log.warning("generated admin token (shown once): %s", generated)
        live: Settings = app.state.settings
        app.state.executor = executor = (
            QueueDispatcher(db) if live.executor == "procrastinate"  # on `atig worker`s
            else JobRunner(db, StepBudget.of(live), live.evaluation_slots) if live.run_jobs
            else IdleExecutor(db))
        await executor.start()
        # the in-process executor sends the webhooks too (on workers, each worker does)
        deliverer = WebhookDeliverer(db, live) if isinstance(executor, JobRunner) else None
        if deliverer is not None:
            await deliverer.start()
        try:
            yield
        finally:
            await app.state.events.close()
            if deliverer is not None:
                await deliverer.stop()
            await executor.stop()
            db.engine.dispose()

    app = FastAPI(
        title="ATIG-DIRL",
        summary="Active task-inference-guided deep inverse reinforcement learning, as a service",
        version="0.1.0", lifespan=lifespan,
    )
    app.state.settings = settings
    app.state.db = db
    app.state.executor = IdleExecutor(db)  # until the lifespan starts the configured one
    app.state.events = EventHub(db, settings.event_poll_seconds)
    app.state.webhook_deliveries = delivery_counts  # for GET /metrics
    app.state.long_polls = Quota()
    # framing, size (the bytes that arrive, counted) and the token, before a body is read
    app.add_middleware(RequestGate, max_bytes=settings.max_body_bytes,
                       authenticate=lambda token: authenticate(db, token),
                       cache_seconds=settings.token_cache_seconds)
    app.add_middleware(SecurityHeaders)
    if settings.cors_origins:
        app.add_middleware(CORSMiddleware, allow_origins=settings.cors_origins,
                           allow_methods=["GET", "POST", "DELETE"], allow_headers=["Authorization",
                                                                          "Content-Type",
                                                                          "Last-Event-ID"])

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # the first few errors and how many there were: a large invalid body must not
        # become a far larger answer
        cap = app.state.settings.max_validation_errors
        found = exc.errors()
        errors = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", ""))[:500],
                   "type": e.get("type", "")} for e in found[:cap]]
        content: dict = {"detail": errors}
        if len(found) > cap:
            content["error_count"] = len(found)
        return JSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, content=content)

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        detail = exc.detail
        if exc.status_code == status.HTTP_405_METHOD_NOT_ALLOWED:
            headers["Allow"] = ", ".join(sorted(allowed_methods(app, request.scope)))
        elif exc.status_code == status.HTTP_413_CONTENT_TOO_LARGE:
            detail = f"request body is over the {app.state.settings.max_body_bytes}-byte limit"
        return JSONResponse({"detail": detail}, status_code=exc.status_code, headers=headers)

    from .api.errors import install as install_domain_errors
    install_domain_errors(app)  # each domain error as its HTTP status
    app.include_router(maps.router)
    app.include_router(jobs.router)
    app.include_router(jobs.defaults_router)
    app.include_router(queries.router)
    app.include_router(demonstrators.router)
    app.include_router(metrics.router)
    app.include_router(webhooks.router)

    @app.get("/api/health", tags=["meta"], summary="Liveness (no token needed)")
    async def health() -> dict[str, str]:  # on the event loop: no thread hop, nothing blocks
        return {"status": "ok"}

    vocabulary_js = es_module()  # the browser's names for what the server says

    @app.get("/static/vocabulary.js", include_in_schema=False)
    def vocabulary() -> Response:  # before the static mount, which would shadow it
        return Response(vocabulary_js, media_type="text/javascript")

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


def allowed_methods(app: FastAPI, scope) -> set[str]:
    """Every method some route takes at the request's path (for the ``Allow`` of a 405),
    asked of the router's own matching, so included routers and mounts count too."""
    allowed: set[str] = set()
    # inside a mount the scope's root_path has grown by the mount's prefix: match from the top
    root = scope.get("app_root_path", scope.get("root_path", ""))
    for method in ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE"):
        probe = {**scope, "method": method, "root_path": root}
        for route in app.router.routes:
            if route.matches(probe)[0] is Match.FULL:
                # a mount here is the static files, which take GET and HEAD only
                allowed |= {"GET", "HEAD"} if isinstance(route, Mount) else {method}
                break
    if "GET" in allowed and not scope.get("path", "").endswith("/events"):
        allowed.add("HEAD")  # the request gate answers HEAD as GET (not on event streams)
    return allowed

"""``GET /metrics`` (Prometheus text format): for the admin token, or for the separate
``ATIG_METRICS_TOKEN`` a scraper may hold without being able to do anything else."""

from __future__ import annotations

import hmac

from fastapi import APIRouter, Header, Request
from fastapi.responses import PlainTextResponse
from starlette.concurrency import run_in_threadpool

from ..jobs import metrics
from .auth import authenticate, unauthorized

router = APIRouter(tags=["meta"])
CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


@router.get("/metrics", summary="Prometheus metrics (admin token or ATIG_METRICS_TOKEN)",
            response_class=PlainTextResponse)
async def read_metrics(request: Request,
                       authorization: str | None = Header(None)) -> PlainTextResponse:
    scheme, _, token = (authorization or "").partition(" ")
    if scheme.lower() != "bearer" or not token:
        raise unauthorized("missing bearer token (the admin token or ATIG_METRICS_TOKEN)")
    db = request.app.state.db
    separate = request.app.state.settings.metrics_token
    if not (separate and hmac.compare_digest(separate.encode(), token.encode())):
        who = await run_in_threadpool(authenticate, db, token)
        if who is None or not who.admin:
            raise unauthorized("the metrics take the admin token or ATIG_METRICS_TOKEN")
    deliveries = getattr(request.app.state, "webhook_deliveries", None)
    body = await run_in_threadpool(metrics.render, db,
                                   deliveries(db) if deliveries is not None else None)
    return PlainTextResponse(body, media_type=CONTENT_TYPE)
